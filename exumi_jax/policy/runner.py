"""Running a trained policy in a simulated task: the controller with its action queue.

:class:`PolicyController` is a controller for :func:`exumi_jax.sim.tasks.rollout.rollout`: it
keeps the recent observations, builds the policy's observation exactly as the training samples
are built (:func:`exumi_jax.data.policy_samples.observation`), samples a normalized action
chunk (DDIM), un-normalizes it with the run's statistics, turns the relative poses into
absolute targets from the pose at planning time (UMI), and executes the first
``action_execute`` (8) of the 16 actions, one per control step, before it plans again.
"""

from __future__ import annotations

import jax
import numpy as np
from flax import nnx

from exumi_jax.batch import HISTORY_FRAMES, OBS_HORIZON
from exumi_jax.data.policy_samples import observation, pose_mats
from exumi_jax.deploy import chunk_to_actions  # one implementation: the artifact runs it too
from exumi_jax.policy.trainer import LoadedPolicy

__all__ = ["PolicyController", "chunk_to_actions"]


class PolicyController:
    """Controller of a loaded policy; ``execute`` overrides ``action_execute``."""

    keep = OBS_HORIZON + HISTORY_FRAMES - 1  # observations the next plan needs

    def __init__(self, policy: LoadedPolicy, execute: int | None = None, seed: int = 0):
        self.policy = policy
        self.execute = execute or policy.model.cfg.action_execute
        self.base_seed = seed
        graphdef, state = nnx.split(policy.model)

        @jax.jit
        def predict(state, obs, key):
            return nnx.merge(graphdef, state).predict_action(obs, key)

        self._state, self._predict = state, predict
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self.history: list[dict[str, np.ndarray]] = []
        self.queue: list[np.ndarray] = []
        self.key = jax.random.fold_in(jax.random.key(self.base_seed), 0 if seed is None else seed)
        self.plans = 0

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        self.history = (self.history + [obs])[-self.keep :]
        if not self.queue:
            self.queue = list(self._plan())
        return self.queue.pop(0)[None]

    def _plan(self) -> np.ndarray:
        h = self.history
        poses = pose_mats(np.stack([o["robot0_eef_pos"] for o in h]),
                          np.stack([o["robot0_eef_rot_axis_angle"] for o in h]))  # fmt: skip
        widths = np.array([float(o["robot0_gripper_width"][0]) for o in h])
        obs = observation(
            np.stack([o["camera0_rgb"] for o in h]),
            np.stack([o["tactile_combined"] for o in h]),
            poses, widths, len(h) - 1, self.policy.proprio_stats,
        )  # fmt: skip
        batch = {k: v[None] for k, v in obs.items()}
        self.key, sub = jax.random.split(self.key)
        chunk = np.asarray(jax.device_get(self._predict(self._state, batch, sub)))[0]
        chunk = self.policy.action_stats.unnormalize(chunk).astype(np.float64)
        self.plans += 1
        return chunk_to_actions(chunk, poses[-1], widths[-1])[: self.execute]
