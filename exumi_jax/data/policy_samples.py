"""Policy training samples from a demonstration store (Diffusion Policy / UMI conventions).

A sample is one control step ``t`` of one episode:

- ``obs_rgb`` ``(To, S, S, 3)`` float32 in [0, 1]: the wrist camera at steps ``t-To+1 .. t``;
- ``obs_proprio`` ``(To, 10)``: the TCP pose of each of those steps relative to the pose at
  ``t`` (position m + rot6d), then the width (m), normalized with the proprio statistics;
- ``obs_tactile`` ``(To, K, R, R, 3)`` float32 in [0, 1]: for each observation step, its
  ``K = HISTORY_FRAMES`` most recent tactile frames (last = that step), as TPP reads them;
- ``action`` ``(Ta, 10)``: the poses at ``t+1 .. t+Ta`` relative to the pose at ``t`` plus
  their widths relative to the width at ``t`` (m), normalized with the action statistics (the
  TCP tracks its targets in the simulator, so the next recorded pose is the action taken). The
  width is relative too: a grasp holds by a fraction of a millimetre of squeeze, which an
  absolute width of 12-16 mm would have to hit to 2 %; holding still is 0;
- ``valid`` (bool): False only on the padding of the last validation batch.

Steps before the episode's start repeat its first frame and steps after its end its last (the
gripper holds still), as Diffusion Policy pads. Episodes are split with
:func:`~exumi_jax.data.chunks.split_episodes` (one in ``val_every`` to validation); the
statistics come from the training episodes. Train batches draw ``(episode, t)`` uniformly (or
weighted by ``PolicyDataConfig.width_change_weight``) from
``(seed, index)``, so grain's iterator state is the whole data state of a run.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import grain
import numpy as np

from exumi_jax import geometry
from exumi_jax.batch import (
    ACTION,
    ACTION_HORIZON,
    HISTORY_FRAMES,
    OBS_HORIZON,
    OBS_PROPRIO,
    OBS_RGB,
    OBS_TACTILE,
)
from exumi_jax.data.chunks import split_episodes
from exumi_jax.data.pipeline import process_shard
from exumi_jax.data.stats import ActionNormalizer
from exumi_jax.data.store import open_dataset
from exumi_jax.geometry import pose_mats

__all__ = [
    "PolicyDataConfig",
    "PolicySource",
    "observation",
    "pose_mats",  # re-exported from exumi_jax.geometry
    "relative_actions",
    "proprio",
]


@dataclass
class PolicyDataConfig:
    """``val_every``: one episode in this many goes to validation; ``split_seed``: which.

    ``width_change_weight``: how much more often a training step is drawn when its action
    chunk changes the gripper width by more than ``width_change_m`` (m) somewhere; 1 draws
    every step equally. The reactions that make a task tactile (squeezing when the knob starts
    to slip) are a control step or two per demonstration, swamped by the steps that only move;
    drawing them more often is the standard remedy for rare, decisive samples. The grasps and
    releases change the width too, so they are drawn more often as well.
    """

    val_every: int = 10
    split_seed: int = 0
    width_change_weight: float = 1.0
    width_change_m: float = 0.0005

    def __post_init__(self) -> None:
        if self.val_every < 2:
            raise ValueError(f"policy data val_every must be >= 2, got {self.val_every}")
        if not self.width_change_weight >= 1.0:
            raise ValueError(
                f"policy data width_change_weight must be >= 1 (1 = every step equally), got "
                f"{self.width_change_weight}"
            )
        if not self.width_change_m > 0:
            raise ValueError(f"policy data width_change_m must be > 0 m, got {self.width_change_m}")


def _pose10(rel: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Relative poses ``(N, 4, 4)`` and widths ``(N,)`` -> ``(N, 10)`` pos + rot6d + width."""
    rot6d = geometry.mat_to_rot6d(rel[:, :3, :3])
    return np.concatenate([rel[:, :3, 3], rot6d, width[:, None]], axis=1).astype(np.float32)


def relative_actions(poses: np.ndarray, widths: np.ndarray, t: int, horizon: int) -> np.ndarray:
    """Un-normalized action chunk ``(horizon, 10)`` at step ``t`` of an episode's poses
    ``(N, 4, 4)`` and widths ``(N,)``: poses and widths relative to those at ``t``."""
    idx = np.minimum(np.arange(t + 1, t + 1 + horizon), len(poses) - 1)
    return _pose10(geometry.relative_pose(poses[t], poses[idx]), widths[idx] - widths[t])


def proprio(poses: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """Un-normalized proprioception ``(To, 10)`` of the observation steps' poses ``(To, 4, 4)``
    (the last is the current one) and widths ``(To,)``."""
    return _pose10(geometry.relative_pose(poses[-1], poses), widths)


def _obs_steps(t: int) -> np.ndarray:
    return np.maximum(np.arange(t - OBS_HORIZON + 1, t + 1), 0)


def observation(
    rgb: np.ndarray,
    tactile: np.ndarray,
    poses: np.ndarray,
    widths: np.ndarray,
    t: int,
    proprio_stats: ActionNormalizer,
) -> dict[str, np.ndarray]:
    """The policy's observation at step ``t`` of a recorded (or live) episode: ``rgb`` ``(N, S,
    S, 3)`` and ``tactile`` ``(N, R, R, 3)`` uint8, ``poses`` ``(N, 4, 4)``, ``widths`` ``(N,)``
    m; keys and shapes of the module docstring (no batch axis). The training samples and the
    controller that runs a policy both build it here."""
    steps = _obs_steps(t)
    hist = np.maximum(steps[:, None] + np.arange(-HISTORY_FRAMES + 1, 1)[None], 0)
    return {
        OBS_RGB: rgb[steps].astype(np.float32) / 255.0,
        OBS_PROPRIO: proprio_stats.normalize(proprio(poses[steps], widths[steps])),
        OBS_TACTILE: tactile[hist].astype(np.float32) / 255.0,
    }


class PolicySource:
    """The demonstrations of ``path`` in memory, split into train / val episodes.

    ``loader(split, batch_size)`` gives grain ``IterDataset`` s (train: endless random steps;
    val: every step of the validation episodes once, in order, the last batch padded);
    ``action_stats`` / ``proprio_stats`` (:class:`ActionNormalizer`) and ``mean_chunk`` (the
    mean normalized action chunk) come from the train split; ``max_episodes`` > 0 keeps only
    the store's first episodes (the few-demonstrations setting).
    """

    def __init__(
        self, path: str | os.PathLike, cfg: PolicyDataConfig, seed: int = 0, max_episodes: int = 0
    ):
        self.path, self.cfg, self.seed = Path(path), cfg, seed
        store = open_dataset(self.path)
        count = store.num_episodes if max_episodes <= 0 else max_episodes
        if count > store.num_episodes:
            raise ValueError(
                f"{self.path} holds {store.num_episodes} episodes, fewer than the "
                f"{max_episodes} asked for"
            )
        need = ("camera0_rgb", "tactile_combined", "robot0_eef_pos", "robot0_eef_rot_axis_angle",
                "robot0_gripper_width")  # fmt: skip
        missing = [k for k in need if k not in store.frame_spec()]
        if missing:
            raise KeyError(f"{self.path}: a demonstration store needs {list(need)}; no {missing}")
        self.attrs = store.attrs
        self.episodes = []
        for e in range(count):
            ep = store.episode(e, need)
            self.episodes.append(
                {
                    "rgb": ep["camera0_rgb"],
                    "tactile": ep["tactile_combined"],
                    "poses": pose_mats(ep["robot0_eef_pos"], ep["robot0_eef_rot_axis_angle"]),
                    "width": ep["robot0_gripper_width"].reshape(-1).astype(np.float64),
                }
            )
        self.splits = split_episodes(len(self.episodes), cfg.split_seed, cfg.val_every)
        train = self.splits["train"]
        acts = [
            relative_actions(self.episodes[e]["poses"], self.episodes[e]["width"], t,
                             ACTION_HORIZON)
            for e in train for t in range(len(self.episodes[e]["width"]))
        ]  # fmt: skip
        props = [self._proprio(e, t) for e in train for t in range(len(self.episodes[e]["width"]))]
        acts = np.stack(acts)  # (train steps, Ta, 10)
        self.action_stats = ActionNormalizer.fit(acts)
        # the no-learning baseline of the policy's eval: the mean normalized chunk (Ta, 10)
        self.mean_chunk = self.action_stats.normalize(acts).mean(axis=0)
        self.proprio_stats = ActionNormalizer.fit(np.stack(props))
        self.index = {
            s: np.array([(e, t) for e in ids for t in range(len(self.episodes[e]["width"]))],
                        np.int64).reshape(-1, 2)
            for s, ids in self.splits.items()
        }  # fmt: skip
        # which train steps' chunks change the width (the same order as index["train"])
        self.width_changes = np.abs(acts[:, :, -1]).max(axis=1) > cfg.width_change_m
        weights = np.where(self.width_changes, cfg.width_change_weight, 1.0)
        self._cum_weights = np.cumsum(weights) / weights.sum()

    def _proprio(self, e: int, t: int) -> np.ndarray:
        ep, steps = self.episodes[e], _obs_steps(t)
        return proprio(ep["poses"][steps], ep["width"][steps])

    def has_split(self, split: str) -> bool:
        return len(self.index.get(split, ())) > 0

    def info(self, split: str = "train") -> dict:
        return {
            "episodes": len(self.splits[split]),
            "samples_per_epoch": len(self.index[split]),
            "width_change_samples": int(self.width_changes.sum()) if split == "train" else None,
            "action_stats": self.action_stats.to_dict(),
            "proprio_stats": self.proprio_stats.to_dict(),
        }

    def sample(self, e: int, t: int) -> dict[str, np.ndarray]:
        """The sample of step ``t`` of episode ``e`` (see the module docstring)."""
        ep = self.episodes[e]
        act = relative_actions(ep["poses"], ep["width"], t, ACTION_HORIZON)
        obs = observation(ep["rgb"], ep["tactile"], ep["poses"], ep["width"], t,
                          self.proprio_stats)  # fmt: skip
        return {**obs, ACTION: self.action_stats.normalize(act)}

    def loader(
        self,
        split: str,
        batch_size: int,
        num_workers: int = 0,
        shard_index: int | None = None,
        shard_count: int | None = None,
    ) -> grain.IterDataset:
        """Batches of ``batch_size`` for this process (``shard_index`` of ``shard_count``,
        default ``jax.process_index()`` of ``jax.process_count()``): it takes every
        ``shard_count``-th batch, starting at its own, as ``ChunkSource.loader`` does."""
        shard_index, shard_count = process_shard(shard_index, shard_count)
        if not self.has_split(split):
            raise ValueError(f"{self.path}: no {split} episodes (val_every {self.cfg.val_every})")
        index = self.index[split]
        n = len(index)
        if split == "train":
            seed, cum = self.seed, self._cum_weights
            uniform = self.cfg.width_change_weight == 1.0

            def draw(i: int, _: int) -> dict[str, np.ndarray]:
                rng = np.random.default_rng([seed, i])
                # the uniform draw stays integers(n): the runs of earlier versions resume on
                # exactly their sample stream
                k = int(rng.integers(n)) if uniform else int(np.searchsorted(cum, rng.random()))
                return {**self.sample(*index[min(k, n - 1)]), "valid": np.bool_(True)}

            ds = grain.MapDataset.range(n).repeat(None).map_with_index(draw)
        else:

            def fixed(i: int, _: int) -> dict[str, np.ndarray]:
                return {**self.sample(*index[i % n]), "valid": np.bool_(i < n)}

            per_step = batch_size * shard_count  # every process the same number of batches
            ds = grain.MapDataset.range(-(-n // per_step) * per_step).map_with_index(fixed)
        ds = ds.batch(batch_size, drop_remainder=True)[shard_index::shard_count]
        it = ds.to_iter_dataset(grain.ReadOptions(num_threads=1, prefetch_buffer_size=2))
        if num_workers > 0:
            it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=num_workers))
        return it
