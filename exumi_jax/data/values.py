"""Value checks of what the store reads: finite floats, low-dim values within their plausible
ranges (``schema.VALUE_RANGES``), clocks that do not go backwards within an episode. Each
failure is an error naming the dataset, the key, the episode and the frame."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from exumi_jax.data.schema import NON_DECREASING_KEYS, VALUE_RANGES
from exumi_jax.data.zarr_backend import ImplausibleValueError, NonFiniteValueError

__all__ = ["check_values", "check_order"]


def check_values(
    path: Path, key: str, values: np.ndarray, global_frames: np.ndarray,
    episode_of: Callable[[int], tuple[int, int]],
) -> None:  # fmt: skip
    """NaN / inf in the float array ``values`` of ``key`` (its global frames
    ``global_frames``) is an error naming the key, episode and frame; so is a low-dim value
    outside its plausible range (``schema.VALUE_RANGES``)."""
    if not np.issubdtype(values.dtype, np.floating) or values.size == 0:
        return
    ok = np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    if not ok.all():
        bad = np.nonzero(~ok)[0]
        e, f = episode_of(int(global_frames[bad[0]]))
        raise NonFiniteValueError(
            f"{path}: data/{key} has NaN or inf at episode {e}, frame {f}"
            + (f" (and {len(bad) - 1} more frames)" if len(bad) > 1 else "")
        )
    limit = VALUE_RANGES.get(key)
    if limit is None:
        return
    outside = limit.outside(values)
    if outside.any():
        bad = np.nonzero(outside)[0]
        e, f = episode_of(int(global_frames[bad[0]]))
        raise ImplausibleValueError(
            f"{path}: data/{key} is {limit.worst(values[bad[0]]):.6g} {limit.unit} at "
            f"episode {e}, frame {f}, outside the plausible {limit.describe(key)}"
            + (f" (and {len(bad) - 1} more frames)" if len(bad) > 1 else "")
        )


def check_order(
    path: Path, key: str, values: np.ndarray, start: int, ends: np.ndarray,
    episode_of: Callable[[int], tuple[int, int]],
) -> None:  # fmt: skip
    """A clock key (``schema.NON_DECREASING_KEYS``) read for the contiguous global frames
    ``[start, start + len(values))`` may not decrease within an episode (``ends``: the
    exclusive episode ends)."""
    if key not in NON_DECREASING_KEYS or len(values) < 2:
        return
    v = np.asarray(values, np.float64).reshape(len(values), -1)[:, 0]
    with np.errstate(invalid="ignore"):
        back = np.diff(v) < 0
    # a step onto the first frame of the next episode may go back (clocks restart)
    firsts = ends[(ends > start) & (ends < start + len(values))] - start
    back[firsts - 1] = False
    if back.any():
        i = int(np.nonzero(back)[0][0])
        e, f = episode_of(start + i + 1)
        raise ImplausibleValueError(
            f"{path}: data/{key} goes backwards at episode {e}, frame {f}: "
            f"{v[i]!r} then {v[i + 1]!r} (it may not decrease within an episode)"
            + (f" (and {int(back.sum()) - 1} more frames)" if back.sum() > 1 else "")
        )
