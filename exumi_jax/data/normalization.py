"""Action normalization from dataset statistics, saved with the dataset and the model.

Statistics are computed once over (a deterministic sample of) the training chunks' relative
actions and stored in the dataset attributes; the training checkpoint stores them again so a
model carries the normalization it was trained with (as octo does). The rot6d dimensions are
left as they are (they are already in [-1, 1]), as in UMI.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ActionNormalizer", "ROT6D_DIMS"]

ROT6D_DIMS = slice(3, 9)


@dataclass
class ActionNormalizer:
    """``(x - mean) / std`` per action dimension; ``mean``, ``std`` are ``(10,)`` float32."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, actions: np.ndarray, min_std: float = 1e-4) -> ActionNormalizer:
        """Statistics of actions ``(..., 10)``; rot6d dims get mean 0, std 1."""
        flat = np.asarray(actions, np.float64).reshape(-1, actions.shape[-1])
        mean = flat.mean(axis=0)
        std = np.maximum(flat.std(axis=0), min_std)
        mean[ROT6D_DIMS], std[ROT6D_DIMS] = 0.0, 1.0
        return cls(mean.astype(np.float32), std.astype(np.float32))

    @classmethod
    def identity(cls, dim: int = 10) -> ActionNormalizer:
        return cls(np.zeros(dim, np.float32), np.ones(dim, np.float32))

    def normalize(self, actions: np.ndarray) -> np.ndarray:
        return ((actions - self.mean) / self.std).astype(np.float32)

    def unnormalize(self, actions: np.ndarray) -> np.ndarray:
        return (actions * self.std + self.mean).astype(np.float32)

    def to_dict(self) -> dict[str, list[float]]:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> ActionNormalizer:
        return cls(np.asarray(d["mean"], np.float32), np.asarray(d["std"], np.float32))
