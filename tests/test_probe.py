"""Linear probes: a planted linear signal is recovered, a random label scores chance, the labels
are the chunks' current frames, and the probe command writes probe.json for a random encoder."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import TINY_MODEL

from exumi_jax.data.pipeline import ChunkSource, PipelineConfig
from exumi_jax.data.store import open_dataset
from exumi_jax.studies.linear_probe import fit_probe
from exumi_jax.studies.probe import LABELS, probe_labels

ROOT = Path(__file__).resolve().parents[1]


def _planted(rng, n, d=7, noise_dims=5):
    """Features = d informative columns + noise columns; groups of 10 rows (episodes)."""
    x = rng.normal(size=(n, d + noise_dims))
    return x, np.repeat(np.arange(n // 10 + 1), 10)[:n]


def test_a_planted_linear_signal_is_recovered():
    rng = np.random.default_rng(0)
    x, g = _planted(rng, 400)
    xv, _ = _planted(rng, 200)
    w = rng.normal(size=(7, 3))
    y, yv = x[:, :7] @ w + 2.0, xv[:, :7] @ w + 2.0
    res = fit_probe(x, y, g, xv, yv, "regression")
    assert res["rmse"] < 1e-2 * res["rmse_train_mean"] and res["r2"] > 0.999
    assert res["n_train"] == 400 and res["n_val"] == 200
    # a masked column is scored on its valid rows only: garbage there changes nothing
    m, mv = np.ones_like(y, bool), np.ones_like(yv, bool)
    m[:50, 1], mv[:20, 1] = False, False
    y2, yv2 = y.copy(), yv.copy()
    y2[:50, 1], yv2[:20, 1] = 1e6, -1e6
    masked = fit_probe(x, y2, g, xv, yv2, "regression", m, mv)
    assert masked["rmse"] < 1e-2 * masked["rmse_train_mean"]
    # classes that are a linear function of the features: (almost) all right
    cls, clsv = np.argmax(x[:, :3], axis=1), np.argmax(xv[:, :3], axis=1)
    res = fit_probe(x, cls, g, xv, clsv, "classification")
    assert res["accuracy"] > 0.9 and res["f1"] > 0.85 and res["classes"] == [0, 1, 2]
    assert res["chance_accuracy"] < 0.5


def test_a_random_label_scores_chance():
    rng = np.random.default_rng(1)
    x, g = _planted(rng, 1000)
    xv, _ = _planted(rng, 2000)
    y, yv = rng.random(1000) < 0.3, rng.random(2000) < 0.3
    res = fit_probe(x, y, g, xv, yv, "classification")
    assert abs(res["chance_accuracy"] - 0.7) < 0.03 and res["chance_f1"] == 0.0
    assert abs(res["accuracy"] - res["chance_accuracy"]) < 0.03  # nothing to find
    assert res["informative"] and res["val_classes"] == [0, 1]
    # validation rows of one class: any constant prediction is right, the score says nothing
    one = fit_probe(x, y, g, xv, np.zeros(2000, bool), "classification")
    assert not one["informative"] and one["chance_accuracy"] == 1.0
    r = fit_probe(x, rng.normal(size=1000), g, xv, rng.normal(size=2000), "regression")
    assert r["r2"] < 0.01 and r["rmse"] > 0.99 * r["rmse_train_mean"]
    with pytest.raises(ValueError, match="kind"):
        fit_probe(x, y, g, xv, yv, "ranking")


def test_labels_are_those_of_the_current_frames(tiny_dataset):
    store = open_dataset(tiny_dataset)
    episodes, frames = np.array([0, 2, 0, 1]), np.array([5, 3, 17, 0])
    got = probe_labels(store, episodes, frames)
    assert set(got) == set(LABELS)
    for i, (e, f) in enumerate(zip(episodes, frames, strict=True)):
        want = store.frames(int(e), int(f), int(f) + 1)
        np.testing.assert_array_equal(got["normal_force"][0][i], want["sim_normal_force"][0])
        np.testing.assert_array_equal(
            got["tangential_force"][0][i], want["sim_tangential_force"][0].ravel()
        )
        assert got["slip"][0][i] == want["sim_slip"][0]
        assert got["object_id"][0][i] == want["sim_object_id"][0]
        centre, mask = got["contact_center"][0][i], got["contact_center"][1][i]
        np.testing.assert_array_equal(mask, np.repeat(want["sim_contact_center"][0][:, 0] >= 0, 2))
        np.testing.assert_array_equal(centre, want["sim_contact_center"][0].ravel())


def test_probe_command_and_its_errors(tiny_dataset, tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    # TINY_MODEL's shapes, so the programs other tests compiled come from the XLA cache
    model = [f"model.{k}={v}" for k, v in TINY_MODEL.items() if not isinstance(v, dict)]
    model += [f"model.{k}.{kk}={vv}".replace(" ", "") for k, v in TINY_MODEL.items()
              if isinstance(v, dict) for kk, vv in v.items()]  # fmt: skip
    base = [sys.executable, "-m", "experiments.probe", f"data.path={tiny_dataset}", *model,
            "train_chunks=16", "progress=false"]  # fmt: skip
    res = subprocess.run(
        base + ["encoder=random", f"out={tmp_path / 'cli'}"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert (
        "| random |" in res.stdout and "| random |" in (tmp_path / "cli" / "probe.md").read_text()
    )
    saved = json.loads((tmp_path / "cli" / "probe.json").read_text())
    assert set(saved["labels"]) == set(LABELS) and saved["method"] == "random"
    pipe = PipelineConfig(resolution=16, rgb_resolution=16)
    n_val = len(ChunkSource(tiny_dataset, pipe).val_chunks())  # every fixed val chunk is scored
    assert saved["val_chunks"] == n_val and saved["train_chunks"] == 16
    assert saved["feature_dim"] == TINY_MODEL["fusion"]["width"]
    for name, (_, kind, _) in LABELS.items():
        r = saved["labels"][name]
        assert r["kind"] == kind
        if kind == "regression":
            assert np.isfinite(r["rmse"]) and r["rmse_train_mean"] > 0
        else:
            assert 0.0 <= r["accuracy"] <= 1.0 and 0.0 <= r["chance_accuracy"] <= 1.0
    bad = subprocess.run(base + [f"encoder={tmp_path / 'nope'}"], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=600)  # fmt: skip
    assert bad.returncode == 1 and "neither 'random', 'pixels' nor a run directory" in bad.stderr
