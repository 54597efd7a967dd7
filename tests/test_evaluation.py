"""Eval metrics beside their baselines, checked against a hand computation on fixed batches."""

import json

import jax
import numpy as np
import pytest

from exumi_jax.engine.logger import MetricsLogger
from exumi_jax.pretraining.evaluation import beats_persistence_line, evaluate_predictions


def _batches(rng, sizes=(3, 2), shape=(5, 7, 3)):
    out = []
    for b in sizes:
        host = {
            "tactile_history": rng.uniform(size=(b, 4, *shape)).astype(np.float32),
            "tactile_future": rng.uniform(size=(b, 4, *shape)).astype(np.float32),
            "actions": rng.normal(size=(b, 22, 10)).astype(np.float32),
        }
        out.append((host, dict(host)))
    return out


def test_baselines_equal_a_hand_computation():
    rng = np.random.default_rng(3)
    batches = _batches(rng)
    offset = 0.1

    def predict(params, batch, key):  # depends on the actions, so shuffling changes it
        a = np.asarray(batch["actions"])[:, :1, :1, None, None]
        return np.clip(np.asarray(batch["tactile_future"]) + offset + 0.01 * a, 0, 1)

    ev, panel = evaluate_predictions(predict, None, batches, jax.random.key(0))
    true = np.concatenate([h["tactile_future"] for h, _ in batches]).astype(np.float64)
    hist = np.concatenate([h["tactile_history"] for h, _ in batches]).astype(np.float64)
    acts = [np.asarray(h["actions"]) for h, _ in batches]
    pred = np.concatenate([predict(None, h, None) for h, _ in batches])
    shuf = np.concatenate(
        [
            predict(None, dict(h, actions=np.roll(a, 1, axis=0)), None)
            for (h, _), a in zip(batches, acts, strict=True)
        ]
    )
    assert ev["val/chunks"] == 5
    assert ev["val/mse"] == pytest.approx(np.mean((pred - true) ** 2), rel=1e-6)
    assert ev["val/mse_shuffled_actions"] == pytest.approx(np.mean((shuf - true) ** 2), rel=1e-6)
    assert ev["val/mse_shuffled_actions"] != pytest.approx(ev["val/mse"], rel=1e-4)
    pers = np.repeat(hist[:, 3:4], 4, axis=1)
    assert ev["val/mse_persistence"] == pytest.approx(np.mean((pers - true) ** 2), rel=1e-6)
    mean_frame = true.reshape(-1, *true.shape[2:]).mean(axis=0)
    assert ev["val/mse_mean_frame"] == pytest.approx(np.mean((true - mean_frame) ** 2), rel=1e-6)
    per_step = np.mean((pred - true) ** 2, axis=(0, 2, 3, 4))
    np.testing.assert_allclose(ev["val/mse_per_step"], per_step, rtol=1e-6)
    pers_step = np.mean((pers - true) ** 2, axis=(0, 2, 3, 4))
    np.testing.assert_allclose(ev["val/mse_persistence_per_step"], pers_step, rtol=1e-6)
    assert panel[0].shape == (3, 4, 5, 7, 3)

    # a sampler, when given, is scored on the same chunks
    def sample(params, batch, key):
        return np.clip(np.asarray(batch["tactile_future"]) - 0.2, 0, 1)

    ev2, _ = evaluate_predictions(predict, None, batches, jax.random.key(0), sample=sample)
    samples = np.concatenate([sample(None, h, None) for h, _ in batches])
    assert ev2["val/mse_sample"] == pytest.approx(np.mean((samples - true) ** 2), rel=1e-6)
    assert ev2["val/mse"] == ev["val/mse"] and "val/mse_sample" not in ev
    # the end-of-run line says plainly whether persistence is beaten
    assert "beats persistence" in beats_persistence_line(ev)  # pred is the truth + 0.1
    worse = dict(ev, **{"val/mse": ev["val/mse_persistence"] * 1.5})
    assert "does NOT beat persistence" in beats_persistence_line(worse)
    tie = dict(ev, **{"val/mse": ev["val/mse_persistence"] * 0.995})
    assert "does NOT beat persistence by 1 %" in beats_persistence_line(tie)


def test_max_batches_limits_the_chunks():
    rng = np.random.default_rng(4)
    ev, _ = evaluate_predictions(
        lambda p, b, k: np.asarray(b["tactile_future"]), None, _batches(rng), jax.random.key(0), 1
    )
    assert ev["val/chunks"] == 3 and ev["val/mse"] == 0.0


def test_padding_rows_count_in_no_metric():
    """The val loader pads its last batch (``valid`` False): the metrics equal those of the
    unpadded chunks, whatever the padding holds."""
    rng = np.random.default_rng(5)
    plain = _batches(rng, sizes=(3, 2))
    padded = []
    for host, _ in plain:
        b = len(host["actions"])
        junk = {k: rng.uniform(size=(4 - b, *v.shape[1:])).astype(v.dtype) for k, v in host.items()}
        full = {k: np.concatenate([v, junk[k]]) for k, v in host.items()}
        full["valid"] = np.arange(4) < b
        padded.append((full, dict(full)))
    padded.append(({**padded[0][0], "valid": np.zeros(4, bool)}, padded[0][1]))  # all padding

    def predict(params, batch, key):  # per row (no roll across rows but the shuffled actions)
        return np.clip(np.asarray(batch["tactile_future"]) * 0.9 + 0.01, 0, 1)

    want, _ = evaluate_predictions(predict, None, plain, jax.random.key(0))
    got, panel = evaluate_predictions(predict, None, padded, jax.random.key(0))
    assert got["val/chunks"] == want["val/chunks"] == 5
    for key, value in want.items():
        np.testing.assert_allclose(got[key], value, rtol=1e-12, err_msg=key)
    assert panel[1].shape[0] == 3  # the panel shows real chunks only


def test_logger_keeps_the_per_step_list_and_refuses_nan(tmp_path):
    log = MetricsLogger(tmp_path, "disabled")
    log.log(5, {"val/mse": 0.01, "val/mse_per_step": [0.005, 0.01, 0.012, 0.013]})
    row = json.loads((tmp_path / "metrics.jsonl").read_text())
    assert row == {"step": 5, "val/mse": 0.01, "val/mse_per_step": [0.005, 0.01, 0.012, 0.013]}
    with pytest.raises(FloatingPointError, match="val/mse_per_step"):
        log.log(6, {"val/mse_per_step": [0.1, float("nan")]})
