"""Eval metrics beside their baselines, checked against a hand computation on fixed batches."""

import json

import jax
import numpy as np
import pytest

from exumi_jax.training.evaluation import beats_persistence_line, evaluate_predictions
from exumi_jax.training.logger import MetricsLogger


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
    assert panel[0].shape == (3, 4, 5, 7, 3)
    # the end-of-run line says plainly whether persistence is beaten
    assert "beats persistence" in beats_persistence_line(ev)  # pred is the truth + 0.1
    worse = dict(ev, **{"val/mse": ev["val/mse_persistence"] * 1.5})
    assert "does NOT beat persistence" in beats_persistence_line(worse)


def test_max_batches_limits_the_chunks():
    rng = np.random.default_rng(4)
    ev, _ = evaluate_predictions(
        lambda p, b, k: np.asarray(b["tactile_future"]), None, _batches(rng), jax.random.key(0), 1
    )
    assert ev["val/chunks"] == 3 and ev["val/mse"] == 0.0


def test_logger_keeps_the_per_step_list_and_refuses_nan(tmp_path):
    log = MetricsLogger(tmp_path, "disabled")
    log.log(5, {"val/mse": 0.01, "val/mse_per_step": [0.005, 0.01, 0.012, 0.013]})
    row = json.loads((tmp_path / "metrics.jsonl").read_text())
    assert row == {"step": 5, "val/mse": 0.01, "val/mse_per_step": [0.005, 0.01, 0.012, 0.013]}
    with pytest.raises(FloatingPointError, match="val/mse_per_step"):
        log.log(6, {"val/mse_per_step": [0.1, float("nan")]})
