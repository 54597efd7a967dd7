"""A pretraining run's predictions on its validation chunks, for looking at them (notebooks).

    from exumi_jax.studies.analysis import tpp_predictions
    p = tpp_predictions("runs/pretrain_tpp_tiny_full", batches=4)
    p.per_step["model"], p.per_step["shuffled actions"], p.per_step["persistence"]

The chunks are the run's fixed validation set (the one its ``val/*`` metrics use, in the same
order), the prediction is the EMA model's point prediction as in the run's evals, and the
shuffled-actions prediction gives each chunk the previous chunk's actions in its batch (the
eval's shuffle, ``evaluation.shuffle_actions``):
the gap between the two is what the action input contributes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from exumi_jax.data.pipeline import ChunkSource
from exumi_jax.pretraining.config import model_pipeline
from exumi_jax.pretraining.evaluation import persistence, shuffle_actions
from exumi_jax.pretraining.model import checkpoint_step, load_run
from exumi_jax.sim.default_dataset import resolve_dataset

__all__ = ["Predictions", "tpp_predictions"]


@dataclass
class Predictions:
    """Validation chunks of a TPP run and its predictions, all ``[0, 1]`` tactile images.

    Attributes:
      history: ``(B, 4, H, W, 3)`` the chunks' history frames (the last is the current one).
      true: ``(B, 4, H, W, 3)`` the true future frames.
      pred: ``(B, 4, H, W, 3)`` the point prediction.
      pred_shuffled: ``(B, 4, H, W, 3)`` the prediction with each chunk's actions replaced by
        the previous chunk's in its batch.
      per_step: ``{"model", "shuffled actions", "persistence"} -> (4,)`` pixel MSE per future
        step over the ``B`` chunks (persistence: the current frame repeated).
      step: the checkpoint's step.
      dataset: the dataset the chunks come from.
    """

    history: np.ndarray
    true: np.ndarray
    pred: np.ndarray
    pred_shuffled: np.ndarray
    per_step: dict[str, np.ndarray] = field(default_factory=dict)
    step: int = 0
    dataset: str = ""

    def mse(self) -> dict[str, float]:
        """Mean pixel MSE over every future step, per curve of ``per_step``."""
        return {k: float(np.mean(v)) for k, v in self.per_step.items()}


def tpp_predictions(
    run_dir: str | Path,
    batches: int = 2,
    batch_size: int = 16,
    dataset: str | Path | None = None,
    step: int | None = None,
) -> Predictions:
    """The first ``batches`` validation batches of ``batch_size`` chunks of the TPP run
    ``run_dir`` (checkpoint ``step``, None = the newest) and its predictions; ``dataset``
    overrides the run's data (e.g. the same data at another path). Raises ``ValueError`` for a
    BYOL run (it predicts nothing) or a dataset without a validation split."""
    model, _, cfg = load_run(run_dir, step)
    if cfg.method != "tpp":
        raise ValueError(f"{run_dir}: a {cfg.method} run predicts no tactile frames")
    path = Path(dataset) if dataset is not None else resolve_dataset(cfg.data, progress=False)
    source = ChunkSource(path, model_pipeline(cfg), cfg.trainer.seed)
    if not source.has_split("val"):
        raise ValueError(f"{path}: no validation episodes, so no validation chunks")
    graphdef, state = nnx.split(model)
    steps = cfg.trainer.eval_point_steps

    @jax.jit
    def predict(state, batch, key):
        return nnx.merge(graphdef, state).predict(batch, key, steps, temperature=0.0)

    keys = model.batch_keys
    out: dict[str, list[np.ndarray]] = {"history": [], "true": [], "pred": [], "shuffled": []}
    it = iter(source.loader("val", batch_size))
    try:
        for b, host in enumerate(it):
            if b >= batches:
                break
            batch = {k: jnp.asarray(host[k]) for k in keys}
            shuffled = shuffle_actions(batch)
            key = jax.random.fold_in(jax.random.key(cfg.trainer.seed), b)
            keep = np.asarray(host.get("valid", np.ones(batch_size, bool)), bool)
            out["history"].append(np.asarray(host["tactile_history"])[keep])
            out["true"].append(np.asarray(host["tactile_future"])[keep])
            out["pred"].append(np.asarray(predict(state, batch, key))[keep])
            out["shuffled"].append(np.asarray(predict(state, shuffled, key))[keep])
    finally:
        if hasattr(it, "close"):
            it.close()
    if not out["true"]:
        raise ValueError(f"{path}: the validation loader gave no batch")
    history, true, pred, shuffled = (np.concatenate(out[k]) for k in out)

    def per_step(p: np.ndarray) -> np.ndarray:
        return np.mean(np.square(p - true), axis=(0, 2, 3, 4))

    curves = {
        "model": per_step(pred),
        "shuffled actions": per_step(shuffled),
        "persistence": per_step(persistence(history, true.shape[1])),
    }
    at = step if step is not None else checkpoint_step(run_dir)
    return Predictions(history, true, pred, shuffled, curves, at, str(path))
