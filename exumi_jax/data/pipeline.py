"""grain pipeline of TPP chunks: deterministic, resumable, sharded, with rejection sampling.

    source = ChunkSource(path, PipelineConfig(resolution=64), seed=0)  # opened once
    source.info("train")                  # candidates, active chunks, acceptance rate
    ds = source.dataset("train")          # unbatched samples, one epoch
    loader = source.loader("train", batch_size=16, num_workers=2)
    it = iter(loader); batch = next(it); state = it.get_state()   # -> the training checkpoint

``chunk_dataset``, ``make_loader`` and ``pipeline_info`` are one-call shorthands that build a
``ChunkSource`` each. Train sample ``i`` of epoch ``e`` is a pure function of ``(seed, e, i)``:
chunk choice (with rejection of chunks none of whose returned frames is active), history draws
and augmentation.
That makes the output independent of the number of workers, lets each JAX process read a
disjoint slice of the sample indices, and makes a restored iterator continue exactly.

The validation set is fixed and does not depend on the training seed: the episode split and the
val chunks (``val_chunks`` accepted chunks shared out evenly over the val episodes and evenly
spaced within each, their history frames drawn once from ``split_seed``, no augmentation) are
functions of the dataset and the config only, so every run, seed and eval sees the same chunks
in the same order (round robin over the val episodes, so batch neighbours differ). The val
loader pads its last batch with copies of the first chunks, flagged ``valid = False``, so no
chunk is dropped and every batch has the same shape.

Sample keys (float images in [0, 1]: the models scale them themselves; the model inputs are the
batch contract of :mod:`exumi_jax.batch`):

| key | shape | meaning |
|---|---|---|
| ``tactile_history`` | (4, H, W, 3) float32 | sorted history frames, last = current |
| ``tactile_future`` | (4, H, W, 3) float32 | the 4 frames of the second half |
| ``actions`` | (A, 10) float32 | relative pose (3 + rot6d 6) + width, normalized |
| ``rgb`` | (H', W', 3) float32 | camera frame at the current time |
| ``frame_indices`` | (8,) int32 | episode frame index of each history and future frame |
| ``episode``, ``start`` | () int32 | where the chunk comes from |
| ``draws`` | () int32 | candidate draws rejection sampling needed |
| ``valid`` | () bool | False on the padding of the val loader's last batch (count nothing) |
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Any

import cv2
import grain
import numpy as np

from exumi_jax.data.chunks import (
    HISTORY,
    LOWDIM,
    ChunkConfig,
    ChunkIndex,
    NoActiveChunksError,
    chunk_actions,
    split_episodes,
    spread_order,
)
from exumi_jax.data.stats import ActionNormalizer, StatsCache, action_stats, frame_activity
from exumi_jax.data.store import DatasetStore, open_dataset

__all__ = [
    "PipelineConfig",
    "ChunkSource",
    "ChunkSampler",
    "chunk_dataset",
    "make_loader",
    "pipeline_info",
    "chunk_actions",
]

log = logging.getLogger(__name__)


@dataclass
class PipelineConfig(ChunkConfig):
    """:class:`ChunkConfig` plus transforms.

    Attributes:
      resolution: model side for tactile images, px (0 = as stored).
      rgb_resolution: model side for the RGB frame, px (0 = as stored).
      augment: colour jitter on RGB (train split only; tactile frames are never augmented:
        a shift or flip changes where the contact is).
      jitter: brightness / contrast / saturation amplitude of the RGB jitter.
      normalize_actions: apply dataset action statistics.
      samples_per_epoch: 0 = one per candidate chunk.
    """

    resolution: int = 0
    rgb_resolution: int = 0
    augment: bool = True
    jitter: float = 0.2
    normalize_actions: bool = True
    samples_per_epoch: int = 0


def _to_float(img: np.ndarray, side: int) -> np.ndarray:
    """uint8 ``(..., H, W, 3)`` -> float32 in [0, 1], resized to ``side`` (0 = keep)."""
    if side and img.shape[-3:-1] != (side, side):
        flat = img.reshape((-1,) + img.shape[-3:])
        interp = cv2.INTER_AREA if img.shape[-3] > side else cv2.INTER_LINEAR
        flat = np.stack([cv2.resize(f, (side, side), interpolation=interp) for f in flat])
        img = flat.reshape(img.shape[:-3] + flat.shape[1:])
    return img.astype(np.float32) / 255.0


def _colour_jitter(rgb: np.ndarray, rng: np.random.Generator, amount: float) -> np.ndarray:
    """Brightness, contrast and saturation jitter of a float RGB image in [0, 1]."""
    b, c, s = 1.0 + rng.uniform(-amount, amount, size=3)
    grey = rgb.mean(axis=-1, keepdims=True)
    out = grey + (rgb - grey) * s
    out = (out - out.mean()) * c + out.mean()
    return np.clip(out * b, 0.0, 1.0).astype(np.float32)


class ChunkSampler:
    """grain ``map_with_index`` transform: global sample index -> sample dict.

    Picklable: worker processes reopen the store lazily from its path (without re-listing its
    chunks: the source checked them when it opened the store).

    ``fixed`` (validation) lists the chunks to return, index ``i`` -> ``fixed[i % len]``, as
    ``(episode, start, frames)`` with the frames drawn once (:class:`ChunkSource`). Index
    ``i >= epoch_len`` is padding (``valid`` False).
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
        fixed: list[tuple[int, int, np.ndarray]] | None = None,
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
            ds = open_dataset(self.path, check_chunks=False)
            self._lowdim = ds.lowdim(LOWDIM)  # NaN / inf: an error naming key, episode, frame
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
            episode, start, frames = self.fixed[int(global_index) % len(self.fixed)]
            draws = 1
        else:
            episode, start, frames, draws = self.index.draw(rng)
        cfg = self.cfg
        current = int(frames[HISTORY - 1])
        tac = ds.take(episode, frames, keys=["tactile_combined"])["tactile_combined"]
        rgb = ds.take(episode, [current], keys=["camera0_rgb"])["camera0_rgb"][0]
        e0, _ = ds.episode_bounds(episode)
        actions = chunk_actions(self._lowdim, e0, start, cfg)
        if cfg.normalize_actions:
            actions = self.normalizer.normalize(actions)
        tac_f = _to_float(tac, cfg.resolution)
        rgb_f = _to_float(rgb, cfg.rgb_resolution)
        if cfg.augment and self.split == "train":
            rgb_f = _colour_jitter(rgb_f, rng, cfg.jitter)
        return {
            "tactile_history": tac_f[:HISTORY],
            "tactile_future": tac_f[HISTORY:],
            "actions": actions,
            "rgb": rgb_f,
            "frame_indices": frames.astype(np.int32),
            "episode": np.int32(episode),
            "start": np.int32(start),
            "draws": np.int32(draws),
            "valid": np.bool_(self.fixed is None or int(global_index) < self.epoch_len),
        }


class ChunkSource:
    """The TPP chunks of one dataset under one config and seed, built once.

    Opens the store once (validating it), computes (or reuses from the cache) the tactile
    activity and the train-split action statistics once, and builds each split's chunk index
    once; :meth:`info`, :meth:`dataset` and :meth:`loader` share them. The dataset is only ever
    read.

    ``seed`` (the training seed) drives the train samples only. The episode split, the action
    statistics and the validation chunks (:meth:`val_chunks`) come from ``cfg.split_seed``.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        cfg: PipelineConfig | None = None,
        seed: int = 0,
        cache_dir: str | os.PathLike | None = None,
    ):
        self.path = str(path)
        self.cfg = cfg or PipelineConfig()
        self.seed = seed
        self.store: DatasetStore = open_dataset(self.path)
        missing = [
            k for k in ("tactile_combined", "camera0_rgb", *LOWDIM) if k not in self.store.keys
        ]
        if missing:
            raise KeyError(f"{self.path}: dataset lacks {missing} needed for TPP chunks")
        self.cache = StatsCache(self.store, cache_dir)
        shares = frame_activity(self.store, self.cfg.pixel_threshold, cache=self.cache)
        self.active = (shares > self.cfg.share_threshold).any(axis=1)
        split_seed = self.cfg.split_seed
        self.splits = split_episodes(self.store.num_episodes, split_seed, self.cfg.val_every)
        self.normalizer = (
            action_stats(self.store, split_seed, self.cfg, cache=self.cache)
            if self.cfg.normalize_actions
            else ActionNormalizer.identity()
        )
        self._samplers: dict[str, ChunkSampler] = {}

    def has_split(self, split: str) -> bool:
        """Whether ``split`` has any episode (a one-episode dataset has no validation split)."""
        self._check_split(split)
        return len(self.splits[split]) > 0

    @staticmethod
    def _check_split(split: str) -> None:
        if split not in ("train", "val"):
            raise ValueError(f"split must be 'train' or 'val', got {split!r}")

    def sampler(self, split: str) -> ChunkSampler:
        """The split's sampler (its chunk index built on first use)."""
        self._check_split(split)
        if split not in self._samplers:
            episodes = self.splits[split]
            where = f"{self.path} ({split} split, {len(episodes)} episodes)"
            if len(episodes) == 0:
                raise NoActiveChunksError(
                    f"{where}: the split is empty ({self.store.num_episodes} episode(s) in the "
                    f"dataset, one in {self.cfg.val_every} goes to validation)"
                )
            ds, cfg = self.store, self.cfg
            index = ChunkIndex(ds.episode_lengths, episodes, self.active, ds.episode_ends, cfg)
            index.check_sampleable(where)
            args = (self.path, index, cfg, self.seed, split, self.normalizer)
            if split == "val":
                fixed = self._fixed_val_chunks(index)
                self._samplers[split] = ChunkSampler(*args, len(fixed), fixed)
            else:
                self._samplers[split] = ChunkSampler(*args, cfg.samples_per_epoch or len(index))
        return self._samplers[split]

    def _fixed_val_chunks(self, index: ChunkIndex) -> list[tuple[int, int, np.ndarray]]:
        """The validation chunks with their frames: ``cfg.val_chunks`` evenly spaced accepted
        chunks (:meth:`ChunkIndex.spaced_chunks`) in :func:`spread_order` (batch neighbours
        from different episodes), the history of each drawn from ``(split_seed, episode,
        start)`` alone (not its position, not the training seed)."""
        cfg = self.cfg
        out = []
        for episode, start in spread_order(index.spaced_chunks(cfg.val_chunks)):
            rng = np.random.default_rng([cfg.split_seed, 0x7A1, episode, start])
            out.append((episode, start, index.frames_for(episode, start, rng)))
        return out

    def val_chunks(self) -> list[tuple[int, int, np.ndarray]]:
        """The fixed validation set, in loader order: ``[(episode, start, frames (8,)), ...]``."""
        return list(self.sampler("val").fixed)

    def info(self, split: str = "train") -> dict:
        """What the pipeline sees: candidates, active chunks, acceptance rate, skipped episodes."""
        sampler = self.sampler(split)
        idx = sampler.index
        return {
            "split": split,
            "episodes": len(self.splits[split]),
            "candidates": len(idx),
            "active_chunks": idx.num_active,
            "acceptance_rate": idx.acceptance_rate,
            "skipped_episodes": list(idx.skipped),
            "samples_per_epoch": sampler.epoch_len,
            "action_stats": self.normalizer.to_dict(),
        }

    def dataset(self, split: str = "train") -> grain.MapDataset:
        """Unbatched samples of one epoch (train) or the fixed validation chunks (val, unpadded)."""
        sampler = self.sampler(split)
        return grain.MapDataset.range(sampler.epoch_len).map_with_index(sampler)

    def loader(
        self,
        split: str,
        batch_size: int,
        num_workers: int = 0,
        num_epochs: int | None = None,
        shard_index: int | None = None,
        shard_count: int | None = None,
        prefetch_buffer: int = 4,
    ) -> grain.IterDataset:
        """Batched loader: an ``IterDataset`` with a checkpointable iterator.

        Train repeats forever by default (``num_epochs=None``) and drops a last partial batch.
        Val runs once over its fixed chunks, the same batches in the same order on every
        iteration; its last batch is padded to ``batch_size`` (every process the same number
        of batches) with copies of the first chunks flagged ``valid = False``, so no chunk is
        dropped and none counts twice. Each JAX process (``shard_index`` of ``shard_count``,
        default ``jax.process_index()`` of ``jax.process_count()``) reads every
        ``shard_count``-th batch of consecutive samples, starting at its own: together they
        read the stream once, and step k's batches are process-for-process the slices of the
        k-th global batch of ``batch_size * shard_count`` consecutive samples.
        """
        if batch_size < 1:
            raise ValueError("batch_size must be >= 1")
        sampler = self.sampler(split)
        shard_index, shard_count = process_shard(shard_index, shard_count)
        if split == "train":
            ds = grain.MapDataset.range(sampler.epoch_len)
            ds = ds.repeat(num_epochs) if num_epochs != 1 else ds
        else:  # padded to whole batches on every process: indices >= epoch_len are padding
            per_step = batch_size * shard_count
            ds = grain.MapDataset.range(-(-sampler.epoch_len // per_step) * per_step)
        # consecutive samples make a batch and process p takes batches p, p + n, ...: together
        # the processes' batches are exactly the consecutive global batches one process
        # loading batch_size * n would read (and the global array puts process 0's rows first)
        ds = ds.map_with_index(sampler)
        ds = ds.batch(batch_size, drop_remainder=True)
        ds = ds[shard_index::shard_count]
        it = ds.to_iter_dataset(
            grain.ReadOptions(num_threads=2, prefetch_buffer_size=prefetch_buffer)
        )
        if num_workers > 0:
            it = it.mp_prefetch(
                grain.MultiprocessingOptions(
                    num_workers=num_workers, per_worker_buffer_size=prefetch_buffer
                )
            )
        return it


def process_shard(shard_index: int | None, shard_count: int | None) -> tuple[int, int]:
    """``(shard_index, shard_count)``, by default this JAX process's ``(process_index,
    process_count)``; ValueError for an index outside ``[0, shard_count)``."""
    if shard_index is None or shard_count is None:
        import jax

        shard_index, shard_count = jax.process_index(), jax.process_count()
    if not 0 <= shard_index < shard_count:
        raise ValueError(f"shard_index {shard_index} not in [0, {shard_count})")
    return shard_index, shard_count


def chunk_dataset(
    path: str | os.PathLike, split: str = "train", seed: int = 0, **options: Any
) -> grain.MapDataset:
    """Shorthand: ``ChunkSource(path, PipelineConfig(**options), seed).dataset(split)``."""
    return ChunkSource(path, PipelineConfig(**options), seed).dataset(split)


def pipeline_info(
    path: str | os.PathLike, split: str = "train", seed: int = 0, **options: Any
) -> dict:
    """Shorthand: ``ChunkSource(path, PipelineConfig(**options), seed).info(split)``."""
    return ChunkSource(path, PipelineConfig(**options), seed).info(split)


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
    """Shorthand: ``ChunkSource(path, PipelineConfig(**options), seed).loader(split, ...)``."""
    source = ChunkSource(path, PipelineConfig(**options), seed)
    return source.loader(
        split, batch_size, num_workers, num_epochs, shard_index, shard_count, prefetch_buffer
    )
