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

from exumi_jax.data import tactile

__all__ = ["MetricsLogger", "tactile_to_rgb", "save_panel"]


def tactile_to_rgb(img: np.ndarray) -> np.ndarray:
    """3-channel tactile ``(..., H, W, 3)`` in [0, 1] -> RGB: R = darker, G = brighter."""
    return np.clip(tactile.display_rgb(img), 0, 1)


def save_panel(
    path: Path, pred: np.ndarray, true: np.ndarray, history: np.ndarray, rows: int = 4
) -> Path:
    """A PNG grid: per sample, the history, then true and predicted future frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = min(rows, len(pred))
    cols = history.shape[1] + 2 * pred.shape[1]
    fig, axes = plt.subplots(rows, cols, figsize=(1.2 * cols, 1.3 * rows), squeeze=False)
    for r in range(rows):
        frames = list(history[r]) + list(true[r]) + list(pred[r])
        titles = (
            [f"h{i}" for i in range(history.shape[1])]
            + [f"true+{i + 1}" for i in range(true.shape[1])]
            + [f"pred+{i + 1}" for i in range(pred.shape[1])]
        )
        for c, (f, t) in enumerate(zip(frames, titles, strict=True)):
            ax = axes[r, c]
            ax.imshow(tactile_to_rgb(f))
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(t, fontsize=7)
    fig.suptitle("TPP: red = concave press, green = convex bulge", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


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
