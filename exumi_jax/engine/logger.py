"""Metrics to ``metrics.jsonl`` (always) and wandb (offline by default), plus eval panels.

Panels draw predicted vs true future tactile frames in the 9DTact style: red = darker than the
reference (concave press, channel 2), green = brighter (convex bulge, channel 1).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from exumi_jax import viz

__all__ = ["MetricsLogger", "save_panel"]


def save_panel(
    path: Path, pred: np.ndarray, true: np.ndarray, history: np.ndarray, rows: int = 4
) -> Path:
    """A PNG grid (:func:`exumi_jax.viz.prediction_figure`): per sample, the history, then true
    and predicted future frames."""
    return viz.save_figure(viz.prediction_figure(pred, true, history, rows), path, dpi=80)


class MetricsLogger:
    """Appends JSON rows to ``run_dir/metrics.jsonl`` and mirrors them to wandb."""

    def __init__(
        self,
        run_dir: Path,
        wandb_mode: str = "offline",
        config: dict | None = None,
        project: str = "exumi_jax",
        write: bool = True,
    ):
        """``write=False`` (the processes other than 0 of a group): rows are checked (a
        non-finite metric still raises on every process) but not written nor sent."""
        self.path = Path(run_dir) / "metrics.jsonl"
        self.write = write
        self.run = None
        if wandb_mode not in ("offline", "online", "disabled"):
            raise ValueError(f"wandb mode must be offline, online or disabled, got {wandb_mode!r}")
        if not write:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if wandb_mode != "disabled":
            import wandb

            os.environ.setdefault("WANDB_SILENT", "true")
            self.run = wandb.init(
                project=project,
                mode=wandb_mode,
                dir=str(run_dir),
                config=config,
                resume="allow",
                id=Path(run_dir).resolve().name[:64],
            )

    def log(self, step: int, metrics: dict[str, Any]) -> None:
        row: dict[str, Any] = {"step": int(step)}
        flat = {}  # wandb gets one scalar per list element (val/mse_per_step/1 ...)
        for k, v in metrics.items():
            values = [float(x) for x in v] if isinstance(v, list | tuple | np.ndarray) else None
            for x in values if values is not None else [float(v)]:
                if not math.isfinite(x):
                    raise FloatingPointError(f"step {step}: {k} = {v} is not finite")
            row[k] = values if values is not None else float(v)
            if values is None:
                flat[k] = row[k]
            else:
                flat.update({f"{k}/{i + 1}": x for i, x in enumerate(values)})
        if not self.write:
            return
        with self.path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        if self.run is not None:
            self.run.log(flat, step=int(step))

    def image(self, step: int, key: str, path: Path) -> None:
        if self.run is not None:
            import wandb

            self.run.log({key: wandb.Image(str(path))}, step=int(step))

    def close(self) -> None:
        if self.run is not None:
            self.run.finish()
