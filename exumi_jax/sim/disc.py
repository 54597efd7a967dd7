"""A toy tactile world whose future is a deterministic function of the history and the actions:
a disc pressed into the pad by the actions. It is the smallest check that a predictor learns
from its inputs at all: persistence cannot follow the pressure, a model that reads
the actions can, and shuffling the actions across the batch breaks it.

Batches follow the pretraining contract (``data.pipeline``; images in [0, 1]):
``tactile_history (B, 4, R, R, 3)``, ``tactile_future (B, 4, R, R, 3)``, ``actions (B, A, 10)``,
``rgb (B, 8, 8, 3)`` (black: the world has no camera), ``frame_indices (B, 8)``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["DISC_RESOLUTION", "DISC_ACTIONS", "disc_batch"]

DISC_RESOLUTION = 16  # frame side, pixels
DISC_ACTIONS = 8  # action steps, 2 per future frame
PRESS_STD = 0.058  # std of a uniform(-0.1, 0.1) pressure step: actions are divided by it


def disc_batch(
    rng: np.random.Generator, b: int, res: int = DISC_RESOLUTION, actions: int = DISC_ACTIONS
) -> dict[str, np.ndarray]:
    """``b`` chunks of a pad pressed by a disc of radius 4 px at a random place.

    History: 4 identical frames at a random pressure ``p0`` in [0.2, 0.8]. Action step ``k``
    (dim 2, the only non-zero one) changes the pressure by ``press[k]`` in [-0.1, 0.1]
    (normalised to unit variance, as the pipeline's normaliser would); future frame ``j`` shows
    the disc at the pressure after action step ``2 j + 1`` (clipped to [0, 1]). Channels: grey
    0.5, contact ``pressure * disc``, half of it.
    """
    if actions % 4:
        raise ValueError(f"actions must be a multiple of the 4 future frames, got {actions}")
    per_frame = actions // 4
    yy, xx = np.mgrid[0:res, 0:res].astype(np.float32)
    centre = rng.uniform(5, res - 5, size=(b, 2)).astype(np.float32)
    d = np.sqrt(
        (xx[None] - centre[:, 0, None, None]) ** 2 + (yy[None] - centre[:, 1, None, None]) ** 2
    )
    disc = np.clip(4.5 - d, 0.0, 1.0)  # (b, H, W) in [0, 1]

    def frame(pressure: np.ndarray) -> np.ndarray:  # (b,) -> (b, H, W, 3)
        contact = pressure[:, None, None] * disc
        return np.stack([np.full_like(contact, 0.5), contact, 0.5 * contact], axis=-1)

    p0 = rng.uniform(0.2, 0.8, size=b).astype(np.float32)
    press = rng.uniform(-0.1, 0.1, size=(b, actions)).astype(np.float32)
    pressure = np.clip(p0[:, None] + np.cumsum(press, axis=1), 0.0, 1.0)  # (b, A)
    hist = np.stack([frame(p0)] * 4, axis=1)
    fut = np.stack([frame(pressure[:, per_frame * (k + 1) - 1]) for k in range(4)], axis=1)
    act = np.zeros((b, actions, 10), np.float32)
    act[..., 2] = press / PRESS_STD
    return {
        "tactile_history": hist.astype(np.float32),
        "tactile_future": fut.astype(np.float32),
        "actions": act,
        "rgb": np.zeros((b, 8, 8, 3), np.float32),
        "frame_indices": np.tile(np.arange(8, dtype=np.int32), (b, 1)),
    }
