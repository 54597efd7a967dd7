"""Per-frame tactile activity, computed once per dataset and cached in the store.

The 3-channel representation stores ``clip(scale * |g - r|)`` in channels 1 (brighter) and 2
(darker), so ``|g - r| > t`` is ``max(ch1, ch2) > scale * t`` and activity can be derived from
``tactile_combined`` alone, for our datasets and for imported ones alike. The share is computed
per pad (left and right halves of the combined image); a frame is active when either pad's
share exceeds the share threshold.

Cached as ``meta/tactile_active_share`` ``(N, 2)`` float32 with the pixel threshold and scale
in its attrs; a cache made with other settings is recomputed.
"""

from __future__ import annotations

import logging

import numpy as np
from tqdm import tqdm

from exumi_jax.data.store import DatasetStore, open_dataset

__all__ = ["active_shares", "frame_activity", "CACHE_NAME"]

log = logging.getLogger(__name__)
CACHE_NAME = "tactile_active_share"
BLOCK = 256


def active_shares(tactile: np.ndarray, pixel_threshold: float, scale: float) -> np.ndarray:
    """Per-pad active-pixel share ``(N, 2)`` of combined tactile images ``(N, H, W, 3)`` uint8."""
    level = scale * pixel_threshold
    if level >= 255:
        raise ValueError(
            f"scale * pixel_threshold = {level} is not representable below the clip at 255"
        )
    diff = np.maximum(tactile[..., 1], tactile[..., 2])
    half = tactile.shape[2] // 2
    left = (diff[:, :, :half] > level).mean(axis=(1, 2))
    right = (diff[:, :, half:] > level).mean(axis=(1, 2))
    return np.stack([left, right], axis=1).astype(np.float32)


def _tactile_scale(ds: DatasetStore, default: float = 7.0) -> float:
    tactile = ds.attrs.get("tactile", {})
    return float(tactile.get("scale", default)) if isinstance(tactile, dict) else default


def frame_activity(
    ds: DatasetStore, pixel_threshold: float = 10.0, progress: bool = False
) -> np.ndarray:
    """Per-pad active share ``(N, 2)`` for every committed frame, from cache or computed once.

    The cache is written into the store when it is writable (a directory store); read-only
    stores (``.zarr.zip``) get it computed in memory each time, with a log line saying so.
    """
    scale = _tactile_scale(ds)
    want = {"pixel_threshold": float(pixel_threshold), "scale": scale, "num_frames": ds.num_frames}
    cached = ds.read_meta(CACHE_NAME)
    if cached is not None:
        arr, attrs = cached
        if {k: attrs.get(k) for k in want} == want and arr.shape == (ds.num_frames, 2):
            return arr
    n = ds.num_frames
    out = np.zeros((n, 2), np.float32)
    tac = ds.array("tactile_combined")
    for s in tqdm(range(0, n, BLOCK), desc="tactile activity", unit="block", disable=not progress):
        out[s : s + BLOCK] = active_shares(tac[s : min(s + BLOCK, n)], pixel_threshold, scale)
    try:
        writer = ds if ds.writable else open_dataset(ds.path, mode="a")
        writer.write_meta(CACHE_NAME, out, want)
    except Exception as err:  # read-only media, zip stores: keep going, say so
        log.info("%s: activity not cached (%s); computed in memory", ds.path, err)
    return out
