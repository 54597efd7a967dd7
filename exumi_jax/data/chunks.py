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
same sample comes out whatever the number of workers. Rejection sampling draws a candidate
chunk and its history frames and accepts them when one of the 8 frames *returned* (the drawn
history, the current frame, the future) is active; it redraws otherwise, bounded by
``max_draws``. The acceptance rate of that rule is computed exactly (the probability that the
random history draw meets an active frame, averaged over candidates).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.special import comb

from exumi_jax import geometry
from exumi_jax.batch import CHUNK_FRAMES, HISTORY_FRAMES

__all__ = [
    "ChunkConfig",
    "ChunkIndex",
    "NoActiveChunksError",
    "relative_actions",
    "chunk_actions",
    "split_episodes",
    "spread_order",
    "LOWDIM",
]

log = logging.getLogger(__name__)

WINDOW = CHUNK_FRAMES  # tactile steps per chunk (exumi_jax.batch)
HISTORY = HISTORY_FRAMES
LOWDIM = ("robot0_eef_pos", "robot0_eef_rot_axis_angle", "robot0_gripper_width")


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
      val_every: one episode in ``val_every`` goes to validation (7:1 = 8).
      split_seed: seed of the train/val episode split and of the fixed validation chunks. It is
        not the training seed: every run on the same dataset and config validates on the same
        chunks, so their val metrics compare.
      val_chunks: how many fixed validation chunks, shared out evenly over the validation
        episodes and evenly spaced among the chunks each accepts (fewer only when they do not
        hold that many); 0 = every non-overlapping one (one chunk span apart). A total, not a
        per-episode count, so an eval costs the same on a larger dataset.
    """

    tactile_stride: int = 3
    action_stride: int = 1
    pixel_threshold: float = 10.0
    share_threshold: float = 0.01
    reject_inactive: bool = True
    max_draws: int = 200
    val_every: int = 8
    split_seed: int = 0
    val_chunks: int = 256

    def __post_init__(self) -> None:
        if self.tactile_stride < 1 or self.action_stride < 1:
            raise ValueError("tactile_stride and action_stride must be >= 1")
        if self.max_draws < 1:
            raise ValueError("max_draws must be >= 1")
        if self.val_every < 2:
            raise ValueError("val_every must be >= 2")
        for key in ("split_seed", "val_chunks"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"{key} must be an integer >= 0, got {value!r}")

    @property
    def span(self) -> int:
        """Camera frames a chunk covers, first to last tactile step inclusive."""
        return (WINDOW - 1) * self.tactile_stride + 1

    @property
    def num_actions(self) -> int:
        return (self.span - 1) // self.action_stride + 1


def split_episodes(num_episodes: int, seed: int, val_every: int = 8) -> dict[str, np.ndarray]:
    """Deterministic train/val split by episode (``val_every - 1`` : 1), sorted indices.

    ``seed`` is the split seed (:attr:`ChunkConfig.split_seed`), not the training seed."""
    if num_episodes < 1:
        raise ValueError("the dataset has no episodes")
    order = np.random.default_rng([seed, 0x5917]).permutation(num_episodes)
    n_val = 0 if num_episodes < 2 else max(1, int(round(num_episodes / val_every)))
    return {"val": np.sort(order[:n_val]), "train": np.sort(order[n_val:])}


def spread_order(chunks: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """``(episode, start)`` chunks reordered so that neighbours differ: round robin over the
    episodes (in their order), and within an episode of ``k`` chunks the order
    ``0, s, 2 s, ... (mod k)`` with ``s`` the largest integer ``<= k / 2`` prime to ``k``.
    The shuffled-actions baseline gives each chunk its batch neighbour's actions, which must be
    another episode's or far along the same one, not a chunk a few frames away."""
    by_episode: dict[int, list[tuple[int, int]]] = {}
    for chunk in chunks:
        by_episode.setdefault(chunk[0], []).append(chunk)
    spread = []
    for items in by_episode.values():
        k = len(items)
        step = next((d for d in range(k // 2, 0, -1) if np.gcd(d, k) == 1), 1)
        spread.append([items[(t * step) % k] for t in range(k)])
    longest = max((len(items) for items in spread), default=0)
    return [items[t] for t in range(longest) for items in spread if t < len(items)]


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


def chunk_actions(
    lowdim: dict[str, np.ndarray], e0: int, start: int, cfg: ChunkConfig
) -> np.ndarray:
    """Relative actions ``(A, 10)`` of the chunk starting at episode frame ``start``.

    ``lowdim`` holds the whole dataset's pose and width arrays (:data:`LOWDIM`); ``e0`` is the
    episode's first global frame. The current frame is the last history step,
    ``start + 3 * tactile_stride``.
    """
    steps = e0 + start + np.arange(cfg.num_actions) * cfg.action_stride
    current = (HISTORY - 1) * cfg.tactile_stride // cfg.action_stride
    return relative_actions(*(lowdim[k][steps] for k in LOWDIM), current=current)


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
        self._active_frames = np.asarray(active, bool)
        self._offsets = np.concatenate([[0], ends[:-1]]).astype(np.int64)
        self.p_accept = self._acceptance(self._offsets[self.episode] + self.start)
        # a candidate can be accepted when some history draw meets an active frame
        self.active = self.p_accept > 0

    def _acceptance(self, g0: np.ndarray) -> np.ndarray:
        """Per candidate (first global frame ``g0``): the probability that the frames returned
        (3 random earlier history frames, the current frame, the 4 future frames) hold an
        active one. The current and future frames are fixed; the earlier ones are drawn from
        the ``3 * stride`` frames before the current one."""
        if len(g0) == 0:
            return np.zeros(0, np.float64)
        s = self.cfg.tactile_stride
        fixed = g0[:, None] + s * np.arange(HISTORY - 1, WINDOW)[None, :]
        fixed_active = self._active_frames[fixed].any(axis=1)
        cum = np.concatenate([[0], np.cumsum(self._active_frames, dtype=np.int64)])
        pool = (HISTORY - 1) * s
        inactive = pool - (cum[g0 + pool] - cum[g0])
        draws = HISTORY - 1
        p_miss = comb(inactive, draws) / comb(pool, draws)
        return np.where(fixed_active, 1.0, 1.0 - p_miss)

    def __len__(self) -> int:
        return len(self.start)

    @property
    def num_active(self) -> int:
        return int(self.active.sum())

    @property
    def acceptance_rate(self) -> float:
        """Share of draws rejection sampling accepts (1.0 when rejection is off): the mean over
        candidates of the chance that the drawn frames hold an active one."""
        if not self.cfg.reject_inactive:
            return 1.0
        return float(self.p_accept.mean()) if len(self) else 0.0

    def returned_active(self, episode: int, frames: np.ndarray) -> bool:
        """Whether any of the episode frames ``frames`` is active."""
        return bool(self._active_frames[self._offsets[episode] + np.asarray(frames)].any())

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

    def draw(self, rng: np.random.Generator) -> tuple[int, int, np.ndarray, int]:
        """``(episode, start, frames, draws)``: a uniformly drawn candidate and its frame indices
        (:meth:`history_and_future`), redrawn until one of the returned frames is active."""
        for k in range(1, self.cfg.max_draws + 1):
            j = int(rng.integers(len(self)))
            e, st = int(self.episode[j]), int(self.start[j])
            if self.cfg.reject_inactive and not self.active[j]:
                continue  # no history draw can make it active
            frames = self.history_and_future(st, rng)
            if not self.cfg.reject_inactive or self.returned_active(e, frames):
                return e, st, frames, k
        raise NoActiveChunksError(
            f"no active chunk in {self.cfg.max_draws} draws (acceptance rate {self.acceptance_rate:.2%}); "
            "raise max_draws or lower the activity thresholds"
        )

    def frames_for(self, episode: int, start: int, rng: np.random.Generator) -> np.ndarray:
        """Frame indices of the given chunk, history redrawn until a returned frame is active
        (a fixed validation chunk); bounded by ``max_draws``."""
        for _ in range(self.cfg.max_draws):
            frames = self.history_and_future(start, rng)
            if not self.cfg.reject_inactive or self.returned_active(episode, frames):
                return frames
        raise NoActiveChunksError(
            f"episode {episode}, chunk at frame {start}: no active frame in {self.cfg.max_draws} "
            "history draws"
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

    def spaced_chunks(self, total: int) -> list[tuple[int, int]]:
        """``total`` chunks (for validation), ``[(episode, start), ...]`` in (episode, start)
        order; 0 = :meth:`fixed_chunks`. No randomness: a function of the index alone.

        The total is shared out as evenly as the episodes allow (an episode with fewer accepted
        candidates gives all it has and the others take up the rest); within an episode the
        ``k`` picked of its ``n`` accepted candidates (active ones, or all with
        ``reject_inactive`` off) are numbers ``floor((i + 0.5) n / k)``, ``i < k``: distinct,
        evenly spaced and centred."""
        if total < 0:
            raise ValueError(f"val_chunks must be >= 0, got {total}")
        if total == 0:
            return self.fixed_chunks()
        accepted = self.active if self.cfg.reject_inactive else np.ones(len(self), bool)
        episodes = list(dict.fromkeys(self.episode.tolist()))  # index order (sorted)
        starts = {e: self.start[(self.episode == e) & accepted] for e in episodes}
        share, left = {}, total
        for i, e in enumerate(sorted(episodes, key=lambda e: (len(starts[e]), e))):
            share[e] = min(len(starts[e]), -(-left // (len(episodes) - i)))
            left -= share[e]
        out = []
        for e in episodes:
            n, k = len(starts[e]), share[e]
            picks = ((np.arange(k) + 0.5) * n / k).astype(np.int64) if k else []
            out.extend((int(e), int(starts[e][j])) for j in picks)
        return out
