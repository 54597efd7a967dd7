"""What a researcher looks at first in a dataset: its episodes, and how much contact it holds.

    from exumi_jax.data.explore import episode_table, activity_summary
    rows = episode_table(ds)              # one row per episode: frames, seconds, start
    act = activity_summary(ds)            # per-frame / per-chunk active shares, acceptance rate

Works on every store :func:`~exumi_jax.data.store.open_dataset` opens (ours, UMI, the reference
exUMI ``.zarr.zip``). The activity measure is the training pipeline's (``data/stats.py``: a pixel
is active when the brighter or darker channel exceeds ``scale * pixel_threshold``; a frame is
active when either pad's share of active pixels exceeds ``share_threshold``), and the acceptance
rate is the rejection sampler's (:class:`~exumi_jax.data.chunks.ChunkIndex`) over every episode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from exumi_jax.data.chunks import WINDOW, ChunkConfig, ChunkIndex
from exumi_jax.data.stats import frame_activity
from exumi_jax.data.store import DatasetStore

__all__ = ["episode_table", "ActivitySummary", "activity_summary"]


def episode_table(ds: DatasetStore) -> list[dict]:
    """One row per episode: ``episode``, ``frames``, ``seconds`` (first to last timestamp plus
    one frame period), ``fps`` (frames / seconds) and ``start`` (its first timestamp, s)."""
    t = np.asarray(ds.lowdim(["timestamp"])["timestamp"], np.float64)
    rows = []
    for i in range(ds.num_episodes):
        e0, e1 = ds.episode_bounds(i)
        ts = t[e0:e1]
        period = float(np.median(np.diff(ts))) if len(ts) > 1 else 0.0
        seconds = float(ts[-1] - ts[0]) + period
        rows.append(
            {"episode": i, "frames": e1 - e0, "seconds": seconds,
             "fps": (e1 - e0) / seconds if seconds > 0 else float("nan"), "start": float(ts[0])}
        )  # fmt: skip
    return rows


@dataclass
class ActivitySummary:
    """Contact richness of a dataset.

    Attributes:
      frame_shares: ``(N,)`` per frame, the active-pixel share of the more active pad.
      chunk_shares: ``(M,)`` per candidate chunk, the mean of ``frame_shares`` over its 8
        tactile steps (``tactile_stride`` apart).
      active_frame_share: share of frames above ``share_threshold`` (the paper's
        contact-richness figure).
      active_chunk_share: share of candidate chunks rejection sampling can accept.
      acceptance_rate: share of draws rejection sampling accepts.
      share_threshold: the frame activity threshold used.
    """

    frame_shares: np.ndarray
    chunk_shares: np.ndarray
    active_frame_share: float
    active_chunk_share: float
    acceptance_rate: float
    share_threshold: float


def activity_summary(
    ds: DatasetStore, cfg: ChunkConfig | None = None, progress: bool = False
) -> ActivitySummary:
    """:class:`ActivitySummary` of ``ds`` with the chunk settings ``cfg`` (default: the
    pipeline's). Raises ``ValueError`` naming the store when it has no tactile images."""
    cfg = cfg or ChunkConfig()
    if "tactile_combined" not in ds.keys:
        raise ValueError(f"{ds.path}: no tactile_combined key, so no tactile activity")
    shares = frame_activity(ds, cfg.pixel_threshold, progress=progress)  # (N, 2)
    per_frame = shares.max(axis=1)
    active = per_frame > cfg.share_threshold
    index = ChunkIndex(ds.episode_lengths, np.arange(ds.num_episodes), active, ds.episode_ends, cfg)
    offsets = np.concatenate([[0], ds.episode_ends[:-1]]).astype(np.int64)
    g0 = offsets[index.episode] + index.start
    steps = g0[:, None] + cfg.tactile_stride * np.arange(WINDOW)[None, :]
    per_chunk = per_frame[steps].mean(axis=1) if len(g0) else np.zeros(0, np.float32)
    return ActivitySummary(
        frame_shares=per_frame,
        chunk_shares=per_chunk,
        active_frame_share=float(active.mean()) if len(active) else 0.0,
        active_chunk_share=float(index.active.mean()) if len(index) else 0.0,
        acceptance_rate=index.acceptance_rate,
        share_threshold=cfg.share_threshold,
    )
