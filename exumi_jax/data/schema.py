"""The episode schema of docs/design.md and its validation.

An episode is a ``dict[str, np.ndarray]`` of N frames at the camera rate. The required keys,
their shapes and dtypes are fixed (they are the UMI / exUMI names, so datasets move between
the code bases); extra keys (e.g. the synthetic ground-truth labels ``sim_*``) are allowed as
long as they have N leading frames and finite values.

:data:`VALUE_RANGES` bounds the low-dim values to what a hand-held gripper can record (the
store checks them on every read, ``check_dataset`` lists them); a value outside is a unit
mix-up, a tracking blow-up or a damaged chunk, never a pose to train on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "KeySpec",
    "EPISODE_KEYS",
    "IMAGE_KEYS",
    "ValueRange",
    "VALUE_RANGES",
    "NON_DECREASING_KEYS",
    "EEF_POS_LIMIT_M",
    "GRIPPER_WIDTH_RANGE_M",
    "ROTVEC_LIMIT_RAD",
    "EpisodeValidationError",
    "validate_episode",
]


@dataclass(frozen=True)
class KeySpec:
    """Per-frame shape (``None`` = any size) and dtype of one episode key."""

    frame_shape: tuple[int | None, ...]
    dtype: np.dtype
    meaning: str

    def matches(self, frame_shape: tuple[int, ...], dtype: np.dtype) -> bool:
        """A stored array's per-frame shape and dtype fit this key (any float dtype fits a
        float key: UMI writes some floats as float64)."""
        same_kind = dtype == self.dtype or (
            np.issubdtype(dtype, np.floating) and np.issubdtype(self.dtype, np.floating)
        )
        return (
            same_kind
            and len(frame_shape) == len(self.frame_shape)
            and all(s is None or s == d for s, d in zip(self.frame_shape, frame_shape, strict=True))
        )


EPISODE_KEYS: dict[str, KeySpec] = {
    "camera0_rgb": KeySpec((None, None, 3), np.dtype(np.uint8), "wrist camera frame, RGB"),
    "tactile_combined": KeySpec(
        (None, None, 3), np.dtype(np.uint8), "left|right 9DTact 3-channel representation"
    ),
    "robot0_eef_pos": KeySpec((3,), np.dtype(np.float32), "TCP position in the task frame, m"),
    "robot0_eef_rot_axis_angle": KeySpec((3,), np.dtype(np.float32), "TCP rotation vector, rad"),
    "robot0_gripper_width": KeySpec((1,), np.dtype(np.float32), "gripper width, m"),
    "timestamp": KeySpec((), np.dtype(np.float64), "camera-clock time, s"),
}

IMAGE_KEYS = ("camera0_rgb", "tactile_combined")

# Plausible ranges of the low-dim schema keys (docs/data.md). Generous on purpose: they catch
# values no recording can hold, not unusual motions.
EEF_POS_LIMIT_M = 10.0  # |robot0_eef_pos| (norm), m: a room-sized task frame
GRIPPER_WIDTH_RANGE_M = (-0.01, 0.5)  # robot0_gripper_width, m: calibration slack below 0
ROTVEC_LIMIT_RAD = 2 * np.pi + 1e-3  # |robot0_eef_rot_axis_angle| (norm), rad: one turn + slack


@dataclass(frozen=True)
class ValueRange:
    """A plausible range of one low-dim key: each frame's value (or, with ``norm``, the
    Euclidean norm of its vector) must lie in ``[low, high]`` (in ``unit``)."""

    low: float
    high: float
    unit: str
    norm: bool = False

    def outside(self, values: np.ndarray) -> np.ndarray:
        """Per frame ``(N,)`` bool: frame ``i`` of ``values`` ``(N, ...)`` is out of range.
        Non-finite values are not flagged here (the finite check names them)."""
        v = np.asarray(values, np.float64).reshape(len(values), -1)
        if self.norm:
            v = np.linalg.norm(v, axis=1, keepdims=True)
        with np.errstate(invalid="ignore"):
            bad = (v < self.low) | (v > self.high)
        return bad.any(axis=1)

    def worst(self, values: np.ndarray) -> float:
        """The out-of-range number of one frame ``values`` (its norm, or the component furthest
        outside), for the error message."""
        v = np.asarray(values, np.float64).reshape(-1)
        if self.norm:
            return float(np.linalg.norm(v))
        return float(v[np.argmax(np.maximum(self.low - v, v - self.high))])

    def describe(self, key: str) -> str:
        if self.norm:
            return f"|{key}| <= {self.high:g} {self.unit}"
        return f"{key} in [{self.low:g}, {self.high:g}] {self.unit}"


VALUE_RANGES: dict[str, ValueRange] = {
    "robot0_eef_pos": ValueRange(0.0, EEF_POS_LIMIT_M, "m", norm=True),
    "robot0_eef_rot_axis_angle": ValueRange(0.0, ROTVEC_LIMIT_RAD, "rad", norm=True),
    "robot0_gripper_width": ValueRange(*GRIPPER_WIDTH_RANGE_M, "m"),
}

# keys whose values may not decrease within an episode (a clock), s
NON_DECREASING_KEYS = ("timestamp",)


class EpisodeValidationError(ValueError):
    """An episode does not follow the schema; the message names the episode, key and frame."""


def _fail(where: str, msg: str) -> None:
    raise EpisodeValidationError(f"{where}: {msg}")


def validate_episode(
    episode: dict[str, np.ndarray],
    where: str = "episode",
    expected: dict[str, tuple[tuple[int, ...], np.dtype]] | None = None,
    required: tuple[str, ...] | None = None,
) -> int:
    """Check an episode against the schema and return its length N.

    Args:
      episode: key -> array with N leading frames.
      where: how to name the episode in errors (e.g. ``"episode 12 of out.zarr"``).
      expected: optional key -> (per-frame shape, dtype) that an existing store already holds;
        the episode must have exactly these keys with these shapes and dtypes.
      required: the keys that must be present (default: all of ``EPISODE_KEYS``; a store
        imported from a vision-only UMI dataset requires the keys it has).

    Raises:
      EpisodeValidationError: naming the episode, the key and (for values) the first bad frame.
    """
    if not isinstance(episode, dict):
        _fail(where, f"an episode must be a dict of arrays, got {type(episode).__name__}")
    missing = [k for k in (EPISODE_KEYS if required is None else required) if k not in episode]
    if missing:
        _fail(where, f"missing required key(s) {missing}")
    n = None
    for key, value in episode.items():
        if not isinstance(value, np.ndarray):
            _fail(where, f"key {key!r} must be a numpy array, got {type(value).__name__}")
        if value.ndim == 0:
            _fail(where, f"key {key!r} is a scalar; every key needs a leading frame axis")
        if n is None:
            n = value.shape[0]
        elif value.shape[0] != n:
            _fail(where, f"key {key!r} has {value.shape[0]} frames, other keys have {n}")
        spec = EPISODE_KEYS.get(key)
        if spec is not None:
            if value.dtype != spec.dtype:
                _fail(where, f"key {key!r} must be {spec.dtype}, got {value.dtype}")
            shape = value.shape[1:]
            ok = len(shape) == len(spec.frame_shape) and all(
                s is None or s == d for s, d in zip(spec.frame_shape, shape, strict=True)
            )
            if not ok:
                want = (
                    "(N, " + ", ".join("*" if s is None else str(s) for s in spec.frame_shape) + ")"
                )
                _fail(
                    where,
                    f"key {key!r} must have shape {want.replace(', )', ')')}, got {value.shape}",
                )
        if value.shape[0] and (
            np.issubdtype(value.dtype, np.floating)
            or np.issubdtype(value.dtype, np.complexfloating)
        ):  # an empty episode is named below; reshape(0, -1) would fail here
            finite = np.isfinite(value).reshape(value.shape[0], -1).all(axis=1)
            if not finite.all():
                frame = int(np.argmin(finite))
                _fail(where, f"key {key!r} has NaN or inf at frame {frame}")
    if n == 0:
        _fail(where, "episode has no frames")
    ts = episode.get("timestamp")  # absent from UMI stores read as they are
    steps = np.diff(ts) if ts is not None else np.zeros(0)
    if np.any(steps <= 0):
        i = int(np.nonzero(steps <= 0)[0][0])
        _fail(
            where,
            f"key 'timestamp' is not strictly increasing: frame {i} = {ts[i]!r}, "
            f"frame {i + 1} = {ts[i + 1]!r}",
        )
    if expected is not None:
        extra = sorted(set(episode) - set(expected))
        lacking = sorted(set(expected) - set(episode))
        if extra or lacking:
            _fail(where, f"keys differ from the store: unknown {extra}, missing {lacking}")
        for key, (shape, dtype) in expected.items():
            value = episode[key]
            if tuple(value.shape[1:]) != tuple(shape) or value.dtype != np.dtype(dtype):
                _fail(
                    where,
                    f"key {key!r} is {value.dtype}{list(value.shape[1:])} per frame, "
                    f"the store holds {np.dtype(dtype)}{list(shape)}",
                )
    return int(n)
