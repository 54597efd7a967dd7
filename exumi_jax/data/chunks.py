"""TPP training chunks: where they can start, which are active, and how one is assembled.

A chunk is a window of 8 tactile steps of one episode, ``stride`` camera frames apart::

    frames  start, start + s, ..., start + 7 s          (s = tactile stride)
    history 4 sorted frames of the first half [start, start + 4 s): 3 drawn at random, plus the
            current frame start + 3 s (the last history step, where the RGB frame is taken)
    future  start + 4 s, ..., start + 7 s               (the 4 frames of the second half)
    actions every ``action_stride`` camera frame over [start, start + 7 s], as the pose relative
            to the current frame (pos 3 + rot6d 6, UMI's relative representation) and the
            absolute gripper width (1)

Randomness is a pure function of ``(seed, epoch, index)``, never of a worker's RNG, so the
same sample comes out whatever the number of workers. Rejection sampling draws candidate
chunks until one has an active frame, bounded by ``max_draws``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from exumi_jax import geometry

__all__ = ["ChunkConfig", "ChunkIndex", "NoActiveChunksError", "relative_actions", "split_episodes"]

log = logging.getLogger(__name__)

WINDOW = 8
HISTORY = 4


class NoActiveChunksError(RuntimeError):
    """Rejection sampling cannot succeed: no candidate chunk has an active frame."""


@dataclass
class ChunkConfig:
    """How chunks are cut and sampled.

    Attributes:
      tactile_stride: camera frames between tactile steps (3 = 10 Hz tactile at 30 Hz).
      action_stride: camera frames between action steps (1 = every camera frame).
      pixel_threshold: grey levels for the active-pixel measure.
      share_threshold: per-pad share of active pixels above which a frame is active.
      reject_inactive: discard chunks with no active frame (rejection sampling).
      max_draws: candidate draws per sample before giving up (fail fast, never spin).
      val_every: one episode in ``val_every`` goes to validation (15:1 = 16).
    """

    tactile_stride: int = 3
    action_stride: int = 1
    pixel_threshold: float = 10.0
    share_threshold: float = 0.01
    reject_inactive: bool = True
    max_draws: int = 200
    val_every: int = 16

    def __post_init__(self) -> None:
        if self.tactile_stride < 1 or self.action_stride < 1:
            raise ValueError("tactile_stride and action_stride must be >= 1")
        if self.max_draws < 1:
            raise ValueError("max_draws must be >= 1")
        if self.val_every < 2:
            raise ValueError("val_every must be >= 2")

    @property
    def span(self) -> int:
        """Camera frames a chunk covers, first to last tactile step inclusive."""
        return (WINDOW - 1) * self.tactile_stride + 1

    @property
    def num_actions(self) -> int:
        return (self.span - 1) // self.action_stride + 1


def split_episodes(num_episodes: int, seed: int, val_every: int = 16) -> dict[str, np.ndarray]:
    """Deterministic train/val split by episode (``val_every - 1`` : 1), sorted indices."""
    if num_episodes < 1:
        raise ValueError("the dataset has no episodes")
    order = np.random.default_rng([seed, 0x5917]).permutation(num_episodes)
    n_val = 0 if num_episodes < 2 else max(1, int(round(num_episodes / val_every)))
    return {"val": np.sort(order[:n_val]), "train": np.sort(order[n_val:])}


def relative_actions(
    pos: np.ndarray, rotvec: np.ndarray, width: np.ndarray, current: int
) -> np.ndarray:
    """Actions ``(A, 10)``: pose relative to step ``current`` (pos 3 + rot6d 6) + width (1).

    Args:
      pos: ``(A, 3)`` TCP positions, m. rotvec: ``(A, 3)`` rotation vectors. width: ``(A, 1)`` m.
      current: index of the current step in the sequence.
    """
    mats = geometry.pose_to_mat(pos, geometry.rotvec_to_quat(rotvec))
    rel = geometry.relative_pose(mats[current], mats)
    return np.concatenate(
        [rel[:, :3, 3], geometry.mat_to_rot6d(rel[:, :3, :3]), np.asarray(width).reshape(-1, 1)],
        axis=1,
    ).astype(np.float32)


class ChunkIndex:
    """Candidate chunk starts of a set of episodes and their activity.

    Args:
      lengths: frames per episode of the whole dataset.
      episodes: the episodes of this split.
      active: ``(N_frames,)`` bool per global frame (any pad active).
      ends: ``episode_ends`` of the dataset.
      cfg: the chunk config.
    """

    def __init__(
        self,
        lengths: np.ndarray,
        episodes: np.ndarray,
        active: np.ndarray,
        ends: np.ndarray,
        cfg: ChunkConfig,
    ):
        self.cfg = cfg
        span = cfg.span
        starts_ep, starts_fr = [], []
        self.skipped = []
        for e in episodes:
            n = int(lengths[e])
            if n < span:
                self.skipped.append(int(e))
                continue
            starts_ep.append(np.full(n - span + 1, e, np.int64))
            starts_fr.append(np.arange(n - span + 1, dtype=np.int64))
        if self.skipped:
            log.warning(
                "%d episode(s) shorter than one chunk (%d frames) skipped: %s",
                len(self.skipped),
                span,
                self.skipped[:20],
            )
        self.episode = np.concatenate(starts_ep) if starts_ep else np.zeros(0, np.int64)
        self.start = np.concatenate(starts_fr) if starts_fr else np.zeros(0, np.int64)
        offsets = np.concatenate([[0], ends[:-1]]).astype(np.int64)
        # a chunk is active when any of its 8 tactile frames is active
        g0 = offsets[self.episode] + self.start
        steps = g0[:, None] + cfg.tactile_stride * np.arange(WINDOW)[None, :]
        self.active = active[steps].any(axis=1) if len(g0) else np.zeros(0, bool)

    def __len__(self) -> int:
        return len(self.start)

    @property
    def num_active(self) -> int:
        return int(self.active.sum())

    @property
    def acceptance_rate(self) -> float:
        """Share of candidates rejection sampling accepts (1.0 when rejection is off)."""
        if not self.cfg.reject_inactive:
            return 1.0
        return self.num_active / max(len(self), 1)

    def check_sampleable(self, where: str) -> None:
        if len(self) == 0:
            raise NoActiveChunksError(
                f"{where}: no episode is long enough for a {self.cfg.span}-frame chunk"
            )
        if self.cfg.reject_inactive and self.num_active == 0:
            raise NoActiveChunksError(
                f"{where}: none of {len(self)} candidate chunks has an active tactile frame "
                f"(pixel_threshold={self.cfg.pixel_threshold}, share_threshold={self.cfg.share_threshold}); "
                "rejection sampling cannot succeed. Lower the thresholds or set reject_inactive=false."
            )

    def draw(self, rng: np.random.Generator) -> tuple[int, int, int]:
        """``(episode, start, draws)``: a uniformly drawn candidate, redrawn while inactive."""
        for k in range(1, self.cfg.max_draws + 1):
            j = int(rng.integers(len(self)))
            if not self.cfg.reject_inactive or self.active[j]:
                return int(self.episode[j]), int(self.start[j]), k
        raise NoActiveChunksError(
            f"no active chunk in {self.cfg.max_draws} draws (acceptance rate {self.acceptance_rate:.2%}); "
            "raise max_draws or lower the activity thresholds"
        )

    def history_and_future(self, start: int, rng: np.random.Generator) -> np.ndarray:
        """Episode frame indices ``(8,)``: 4 sorted history frames then the 4 future frames."""
        s = self.cfg.tactile_stride
        current = start + (HISTORY - 1) * s
        earlier = np.sort(rng.choice(np.arange(start, current), size=HISTORY - 1, replace=False))
        future = start + s * np.arange(HISTORY, WINDOW)
        return np.concatenate([earlier, [current], future]).astype(np.int64)

    def fixed_chunks(self) -> list[tuple[int, int]]:
        """Non-overlapping active chunks (for validation): ``[(episode, start), ...]``."""
        out = []
        last_ep, next_free = -1, 0
        for j in range(len(self)):
            e, st = int(self.episode[j]), int(self.start[j])
            if e != last_ep:
                last_ep, next_free = e, 0
            if st >= next_free and (self.active[j] or not self.cfg.reject_inactive):
                out.append((e, st))
                next_free = st + self.cfg.span
        return out
