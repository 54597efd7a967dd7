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

from exumi_jax import geometry
from exumi_jax.batch import HISTORY_FRAMES, OBS_HORIZON
from exumi_jax.data.policy_samples import observation, pose_mats
from exumi_jax.sim.tasks.base import encode_action
from exumi_jax.training.policy_train import LoadedPolicy

__all__ = ["PolicyController", "chunk_to_actions"]


def chunk_to_actions(chunk: np.ndarray, current: np.ndarray, width: float) -> np.ndarray:
    """Un-normalized relative chunk ``(Ta, 10)``, the current pose ``(4, 4)`` and width (m) ->
    absolute actions ``(Ta, 10)`` (pos, rot6d, width) for :meth:`TaskEnv.step`."""
    d6 = np.array(chunk[:, 3:9], np.float64)
    a, b = d6[:, :3], d6[:, 3:]
    n1 = np.linalg.norm(a, axis=1)
    n2 = np.linalg.norm(
        b - np.sum(a * b, axis=1, keepdims=True) * a / np.maximum(n1, 1e-12)[:, None] ** 2, axis=1
    )
    # a network's rot6d can be degenerate (both rows ~0 or parallel): keep the orientation there
    bad = (n1 < 1e-6) | (n2 < 1e-6)
    d6[bad] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    rel = np.zeros((len(chunk), 4, 4))
    rel[:, :3, :3] = geometry.rot6d_to_mat(d6)
    rel[:, :3, 3] = chunk[:, :3]
    rel[:, 3, 3] = 1.0
    world = current[None] @ rel
    return np.stack(
        [
            encode_action(w[:3, 3], w[:3, :3], width + float(c[9]))
            for w, c in zip(world, chunk, strict=True)
        ]
    )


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
