"""The layout checks of opening a replay-buffer dataset (``meta/episode_ends``, the ``data/``
arrays, their per-frame shapes and dtypes against the schema), before any frame is read."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr

from exumi_jax.data.schema import EPISODE_KEYS
from exumi_jax.data.zarr_backend import StoreError, describe_error, open_array

__all__ = ["open_layout"]


def open_layout(
    root: zarr.Group, path: Path
) -> tuple[zarr.Array, np.ndarray, dict[str, zarr.Array]]:
    """Check what opening a replay buffer can check without reading frames and return
    ``(meta/episode_ends array, its values (E,) int64, {key: data array})``: both groups,
    ``episode_ends`` readable, non-decreasing and with no empty first episode, every array long
    enough for the committed frames and, for the schema keys, of the schema's per-frame shape
    and dtype. Each failure is a :class:`StoreError` naming the dataset and the array."""
    if "meta" not in root or "episode_ends" not in root["meta"]:
        raise StoreError(f"{path}: not a replay-buffer dataset (no meta/episode_ends)")
    if "data" not in root:
        raise StoreError(f"{path}: not a replay-buffer dataset (no data/ group)")
    ends_arr = _open_array(path, root["meta"], "meta", "episode_ends")
    try:
        ends = np.asarray(ends_arr[:], dtype=np.int64)
    except StoreError:
        raise
    except Exception as err:  # e.g. an integer dtype that numpy cannot cast
        raise StoreError(
            f"{path}: meta/episode_ends cannot be read ({describe_error(err)})"
        ) from err
    if len(ends) and (np.any(np.diff(ends) < 0) or ends[0] < 0):
        raise StoreError(f"{path}: meta/episode_ends is not non-decreasing")
    data = root["data"]
    # array handles are kept: opening a zarr array re-reads its metadata
    arrays = {k: _open_array(path, data, "data", k) for k in data.array_keys()}
    committed = int(ends[-1]) if len(ends) else 0
    if len(ends) and int(ends[0]) == 0:
        raise StoreError(f"{path}: meta/episode_ends starts with an empty episode")
    for key, arr in arrays.items():
        if arr.shape[0] < committed:
            raise StoreError(
                f"{path}: data/{key} has {arr.shape[0]} frames but meta/episode_ends "
                f"commits {committed}: the store is truncated"
            )
        spec = EPISODE_KEYS.get(key)
        if spec is not None and not spec.matches(arr.shape[1:], arr.dtype):
            raise StoreError(
                f"{path}: data/{key} is {arr.dtype}{list(arr.shape[1:])} per frame; the "
                f"schema wants {spec.dtype}{['*' if d is None else d for d in spec.frame_shape]}"
            )
    return ends_arr, ends, arrays


def _open_array(path: Path, group: zarr.Group, where: str, key: str) -> zarr.Array:
    """``group[key]`` as a checked array; a broken ``.zarray`` is a StoreError naming it."""
    try:
        return open_array(group, key)
    except Exception as err:  # JSONDecodeError, an unknown codec, a bad dtype, ...
        raise StoreError(
            f"{path}: {where}/{key}/.zarray cannot be read ({describe_error(err)})"
        ) from err
