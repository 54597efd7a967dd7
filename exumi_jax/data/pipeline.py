"""grain pipeline of TPP chunks: deterministic, resumable, sharded, with rejection sampling.

    ds = chunk_dataset(path, split="train", seed=0)        # unbatched samples, one epoch
    loader = make_loader(path, batch_size=16, seed=0, num_workers=2)
    it = iter(loader); batch = next(it); state = it.get_state()   # -> the training checkpoint

Sample ``i`` of epoch ``e`` is a pure function of ``(seed, e, i)``: chunk choice (with
rejection of chunks whose 8 tactile frames are all inactive), history draws and augmentation.
That makes the output independent of the number of workers, lets each JAX process read a
disjoint slice of the sample indices, and makes a restored iterator continue exactly.

Sample keys (float images in [0, 1], or [-1, 1] with ``value_range="symmetric"``):

| key | shape | meaning |
|---|---|---|
| ``tactile_history`` | (4, H, W, 3) float32 | sorted history frames, last = current |
| ``tactile_future`` | (4, H, W, 3) float32 | the 4 frames of the second half |
| ``actions`` | (A, 10) float32 | relative pose (3 + rot6d 6) + width, normalized |
| ``rgb`` | (H', W', 3) float32 | camera frame at the current time |
| ``frame_indices`` | (8,) int32 | episode frame index of each history and future frame |
| ``episode``, ``start`` | () int32 | where the chunk comes from |
| ``draws`` | () int32 | candidate draws rejection sampling needed |
"""

from __future__ import annotations

import logging
import os
from dataclasses import asdict, dataclass
from typing import Any

import cv2
import grain
import numpy as np

from exumi_jax.data.activity import frame_activity
from exumi_jax.data.chunks import HISTORY, ChunkConfig, ChunkIndex, relative_actions, split_episodes
from exumi_jax.data.normalization import ActionNormalizer
from exumi_jax.data.store import open_dataset

__all__ = ["PipelineConfig", "ChunkSampler", "chunk_dataset", "make_loader", "pipeline_info"]

log = logging.getLogger(__name__)
STATS_SAMPLES = 512
LOWDIM = ("robot0_eef_pos", "robot0_eef_rot_axis_angle", "robot0_gripper_width")


@dataclass
class PipelineConfig(ChunkConfig):
    """:class:`ChunkConfig` plus transforms.

    Attributes:
      resolution: model side for tactile images, px (0 = as stored).
      rgb_resolution: model side for the RGB frame, px (0 = as stored).
      value_range: ``"unit"`` ([0, 1]) or ``"symmetric"`` ([-1, 1]).
      augment: colour jitter on RGB (train split only; tactile frames are never augmented:
        a shift or flip changes where the contact is).
      jitter: brightness / contrast / saturation amplitude of the RGB jitter.
      normalize_actions: apply dataset action statistics.
      samples_per_epoch: 0 = one per candidate chunk.
    """

    resolution: int = 0
    rgb_resolution: int = 0
    value_range: str = "unit"
    augment: bool = True
    jitter: float = 0.2
    normalize_actions: bool = True
    samples_per_epoch: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.value_range not in ("unit", "symmetric"):
            raise ValueError(f"value_range must be 'unit' or 'symmetric', got {self.value_range!r}")


def _to_float(img: np.ndarray, side: int, value_range: str) -> np.ndarray:
    """uint8 ``(..., H, W, 3)`` -> float32 in the value range, resized to ``side`` (0 = keep)."""
    if side and img.shape[-3:-1] != (side, side):
        flat = img.reshape((-1,) + img.shape[-3:])
        interp = cv2.INTER_AREA if img.shape[-3] > side else cv2.INTER_LINEAR
        flat = np.stack([cv2.resize(f, (side, side), interpolation=interp) for f in flat])
        img = flat.reshape(img.shape[:-3] + flat.shape[1:])
    out = img.astype(np.float32) / 255.0
    return out * 2.0 - 1.0 if value_range == "symmetric" else out


def _colour_jitter(rgb: np.ndarray, rng: np.random.Generator, amount: float) -> np.ndarray:
    """Brightness, contrast and saturation jitter of a float RGB image in [0, 1]."""
    b, c, s = 1.0 + rng.uniform(-amount, amount, size=3)
    grey = rgb.mean(axis=-1, keepdims=True)
    out = grey + (rgb - grey) * s
    out = (out - out.mean()) * c + out.mean()
    return np.clip(out * b, 0.0, 1.0).astype(np.float32)


class ChunkSampler:
    """grain ``map_with_index`` transform: global sample index -> sample dict.

    Picklable: worker processes reopen the store lazily from its path.
    """

    def __init__(
        self,
        path: str,
        index: ChunkIndex,
        cfg: PipelineConfig,
        seed: int,
        split: str,
        normalizer: ActionNormalizer,
        epoch_len: int,
        fixed: list[tuple[int, int]] | None = None,
    ):
        self.path, self.index, self.cfg, self.seed, self.split = path, index, cfg, seed, split
        self.normalizer, self.epoch_len, self.fixed = normalizer, epoch_len, fixed
        self._ds = None
        self._lowdim: dict[str, np.ndarray] | None = None

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_ds"], state["_lowdim"] = None, None
        return state

    def _open(self):
        # grain calls this from several threads: publish the store only once its low-dim arrays
        # are loaded, or a second thread sees ``_ds`` set and ``_lowdim`` still None (a CI race)
        if self._ds is None:
            ds = open_dataset(self.path)
            n = ds.num_frames
            self._lowdim = {k: ds.array(k)[:n] for k in LOWDIM}
            self._ds = ds
        return self._ds

    def rng(self, global_index: int) -> np.random.Generator:
        epoch, i = divmod(int(global_index), max(self.epoch_len, 1))
        tag = 0 if self.split == "train" else 1
        return np.random.default_rng([self.seed, tag, epoch, i])

    def __call__(self, global_index: int, _element: Any = None) -> dict[str, np.ndarray]:
        ds = self._open()
        rng = self.rng(global_index)
        if self.fixed is not None:
            episode, start = self.fixed[int(global_index) % len(self.fixed)]
            draws = 1
        else:
            episode, start, draws = self.index.draw(rng)
        frames = self.index.history_and_future(start, rng)
        cfg = self.cfg
        current = int(frames[HISTORY - 1])
        tac = ds.take(episode, frames, keys=["tactile_combined"])["tactile_combined"]
        rgb = ds.take(episode, [current], keys=["camera0_rgb"])["camera0_rgb"][0]
        e0, _ = ds.episode_bounds(episode)
        actions = chunk_actions(self._lowdim, e0, start, cfg)
        if cfg.normalize_actions:
            actions = self.normalizer.normalize(actions)
        tac_f = _to_float(tac, cfg.resolution, "unit")
        rgb_f = _to_float(rgb, cfg.rgb_resolution, "unit")
        if cfg.augment and self.split == "train":
            rgb_f = _colour_jitter(rgb_f, rng, cfg.jitter)
        if cfg.value_range == "symmetric":
            tac_f, rgb_f = tac_f * 2 - 1, rgb_f * 2 - 1
        return {
            "tactile_history": tac_f[:HISTORY],
            "tactile_future": tac_f[HISTORY:],
            "actions": actions,
            "rgb": rgb_f,
            "frame_indices": frames.astype(np.int32),
            "episode": np.int32(episode),
            "start": np.int32(start),
            "draws": np.int32(draws),
        }


def chunk_actions(
    lowdim: dict[str, np.ndarray], e0: int, start: int, cfg: ChunkConfig
) -> np.ndarray:
    """Relative actions ``(A, 10)`` of the chunk starting at episode frame ``start``.

    ``lowdim`` holds the whole dataset's pose and width arrays; ``e0`` is the episode's first
    global frame. The current frame is the last history step, ``start + 3 * tactile_stride``.
    """
    steps = e0 + start + np.arange(cfg.num_actions) * cfg.action_stride
    current = (HISTORY - 1) * cfg.tactile_stride // cfg.action_stride
    return relative_actions(*(lowdim[k][steps] for k in LOWDIM), current=current)


def _build(path: str | os.PathLike, split: str, seed: int, cfg: PipelineConfig) -> ChunkSampler:
    path = str(path)
    if split not in ("train", "val"):
        raise ValueError(f"split must be 'train' or 'val', got {split!r}")
    ds = open_dataset(path)
    missing = [k for k in ("tactile_combined", "camera0_rgb", *LOWDIM) if k not in ds.keys]
    if missing:
        raise KeyError(f"{path}: dataset lacks {missing} needed for TPP chunks")
    shares = frame_activity(ds, cfg.pixel_threshold)
    active = (shares > cfg.share_threshold).any(axis=1)
    episodes = split_episodes(ds.num_episodes, seed, cfg.val_every)[split]
    index = ChunkIndex(ds.episode_lengths, episodes, active, ds.episode_ends, cfg)
    index.check_sampleable(f"{path} ({split} split, {len(episodes)} episodes)")
    normalizer = (
        _action_stats(ds, path, seed, cfg) if cfg.normalize_actions else ActionNormalizer.identity()
    )
    if split == "val":
        fixed = index.fixed_chunks()
        return ChunkSampler(path, index, cfg, seed, split, normalizer, len(fixed), fixed)
    epoch_len = cfg.samples_per_epoch or len(index)
    return ChunkSampler(path, index, cfg, seed, split, normalizer, epoch_len)


def _action_stats(ds, path: str, seed: int, cfg: PipelineConfig) -> ActionNormalizer:
    """Train-split action statistics: from the dataset attrs, or computed once and saved there."""
    key = f"seed{seed}_ts{cfg.tactile_stride}_as{cfg.action_stride}_val{cfg.val_every}"
    cached = ds.attrs.get("action_stats", {}).get(key)
    if cached is not None:
        return ActionNormalizer.from_dict(cached)
    train = split_episodes(ds.num_episodes, seed, cfg.val_every)["train"]
    stats_cfg = PipelineConfig(**{**asdict(cfg), "reject_inactive": False})
    index = ChunkIndex(
        ds.episode_lengths, train, np.ones(ds.num_frames, bool), ds.episode_ends, stats_cfg
    )
    if len(index) == 0:
        return ActionNormalizer.identity()
    rng = np.random.default_rng([seed, 0xA5])
    picks = rng.choice(len(index), size=min(STATS_SAMPLES, len(index)), replace=False)
    n = ds.num_frames
    low = {k: ds.array(k)[:n] for k in LOWDIM}
    acts = []
    for j in picks:
        e, st = int(index.episode[j]), int(index.start[j])
        acts.append(chunk_actions(low, ds.episode_bounds(e)[0], st, cfg))
    normalizer = ActionNormalizer.fit(np.stack(acts))
    try:
        writer = open_dataset(path, mode="a")
        stats = dict(writer.attrs.get("action_stats", {}))
        stats[key] = normalizer.to_dict()
        writer.set_attrs(action_stats=stats)
    except Exception as err:  # read-only store: keep the statistics in memory
        log.info("%s: action statistics not saved (%s)", path, err)
    return normalizer


def chunk_dataset(
    path: str | os.PathLike, split: str = "train", seed: int = 0, **options: Any
) -> grain.MapDataset:
    """Unbatched TPP samples of one epoch (train) or the fixed validation chunks (val).

    ``options`` are :class:`PipelineConfig` fields. Iterating gives dicts of numpy arrays in a
    deterministic order for the seed.
    """
    cfg = PipelineConfig(**options)
    sampler = _build(path, split, seed, cfg)
    return grain.MapDataset.range(sampler.epoch_len).map_with_index(sampler)


def pipeline_info(
    path: str | os.PathLike, split: str = "train", seed: int = 0, **options: Any
) -> dict:
    """What the pipeline sees: candidates, active chunks, acceptance rate, skipped episodes."""
    sampler = _build(path, split, seed, PipelineConfig(**options))
    idx = sampler.index
    return {
        "split": split,
        "candidates": len(idx),
        "active_chunks": idx.num_active,
        "acceptance_rate": idx.acceptance_rate,
        "skipped_episodes": list(idx.skipped),
        "samples_per_epoch": sampler.epoch_len,
        "action_stats": sampler.normalizer.to_dict(),
    }


def make_loader(
    path: str | os.PathLike,
    batch_size: int,
    split: str = "train",
    seed: int = 0,
    num_workers: int = 0,
    num_epochs: int | None = None,
    shard_index: int | None = None,
    shard_count: int | None = None,
    prefetch_buffer: int = 4,
    **options: Any,
) -> grain.IterDataset:
    """Batched loader (drop remainder): an ``IterDataset`` whose iterator state is checkpointable.

    Train repeats forever by default (``num_epochs=None``); val runs once over its fixed chunks.
    Each JAX process reads a disjoint slice of the sample indices (``shard_index`` of
    ``shard_count``, default ``jax.process_index()`` of ``jax.process_count()``).
    """
    if batch_size < 1:
        raise ValueError("batch_size must be >= 1")
    cfg = PipelineConfig(**options)
    sampler = _build(path, split, seed, cfg)
    if shard_index is None or shard_count is None:
        import jax

        shard_index, shard_count = jax.process_index(), jax.process_count()
    if not 0 <= shard_index < shard_count:
        raise ValueError(f"shard_index {shard_index} not in [0, {shard_count})")
    epochs = num_epochs if split == "train" else 1
    ds = grain.MapDataset.range(sampler.epoch_len)
    ds = ds.repeat(epochs) if epochs != 1 else ds
    ds = ds.map_with_index(sampler)
    ds = ds[shard_index::shard_count]
    ds = ds.batch(batch_size, drop_remainder=True)
    it = ds.to_iter_dataset(grain.ReadOptions(num_threads=2, prefetch_buffer_size=prefetch_buffer))
    if num_workers > 0:
        it = it.mp_prefetch(
            grain.MultiprocessingOptions(
                num_workers=num_workers, per_worker_buffer_size=prefetch_buffer
            )
        )
    return it
