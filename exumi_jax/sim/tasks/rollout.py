"""Running a controller on a task: episodes, outcomes, the random floor, rollout GIFs.

A *controller* is any callable ``obs -> actions (k, 10)`` (absolute, see
:mod:`exumi_jax.sim.tasks.base`) with a ``reset(seed)`` method; the experts, :class:`RandomController`
and the learned policy's runner all are. One with ``reads_observations = False`` (the experts and
the random floor: they act on the task's state) is called with None, and an unrecorded episode
of it renders no observation after the reset (``TaskEnv.step(observe=False)``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from exumi_jax import geometry, viz
from exumi_jax.sim.tasks.base import W_MAX, TaskEnv, encode_action

__all__ = ["Outcome", "RandomController", "rollout", "episode_arrays", "save_gif"]


@dataclass
class Outcome:
    """One episode: its seed, whether it succeeded, why it ended, its length (control steps)
    and the task's privileged state at the end."""

    seed: int
    success: bool
    reason: str
    steps: int
    final: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["final"] = {k: (v.item() if hasattr(v, "item") else v) for k, v in self.final.items()}
        return d


class RandomController:
    """The random-policy floor: each step moves the TCP by a uniform random offset (+- ``step``
    m per axis), turns it by up to +- ``turn`` rad about a random axis, and sets a uniform
    random width in [0, W_MAX]. Seeded per episode by ``reset(seed)``."""

    reads_observations = False  # it moves from the TCP's commanded state

    def __init__(self, env: TaskEnv, step: float = 0.01, turn: float = 0.1, seed: int = 0):
        self.env, self.step, self.turn, self.base_seed = env, step, turn, seed
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng([self.base_seed, 0 if seed is None else seed])

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        env, rng = self.env, self.rng
        pos = env.tcp_pos + rng.uniform(-self.step, self.step, 3)
        axis = rng.normal(size=3)
        turn = geometry.quat_to_mat(
            geometry.rotvec_to_quat(axis / np.linalg.norm(axis) * rng.uniform(0, self.turn))
        )
        return encode_action(pos, turn @ env.tcp_rot, float(rng.uniform(0.0, W_MAX)))[None]


def rollout(
    env: TaskEnv, controller, seed: int, record: bool = False
) -> tuple[Outcome, list[dict[str, np.ndarray]]]:
    """Run one episode of ``controller`` from ``env.reset(seed)`` to its end.

    Returns the outcome and, with ``record``, every observation (the reset one first).
    Observations a controller does not read (``reads_observations = False``) are rendered only
    when recorded; the outcome is the same either way.
    """
    obs = env.reset(seed)
    controller.reset(seed)
    observe = record or getattr(controller, "reads_observations", True)
    frames = [obs] if record else []
    done, info = False, env.info()
    while not done:
        obs, done, info = env.step(controller(obs if observe else None), observe=observe)
        if record:
            frames.append(obs)
    final = {k: v for k, v in info.items() if k not in ("success", "reason", "steps")}
    return Outcome(seed, bool(info["success"]), info["reason"], int(info["steps"]), final), frames


def episode_arrays(frames: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stack recorded observations into one episode of the dataset schema (``timestamp`` at the
    control rate is added by the caller). Axis-angle signs are made continuous."""
    ep = {k: np.stack([f[k] for f in frames]) for k in frames[0]}
    quat = geometry.rotvec_to_quat(ep["robot0_eef_rot_axis_angle"].astype(np.float64))
    quat = geometry.quat_continuity(quat)
    ep["robot0_eef_rot_axis_angle"] = geometry.quat_to_rotvec(quat).astype(np.float32)
    return ep


def save_gif(frames: list[dict[str, np.ndarray]], path: str | Path, fps: float = 10.0) -> Path:
    """A GIF of the wrist camera beside both pads (the tactile image scaled to the RGB height)."""
    import cv2
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = []
    for f in frames:
        rgb = f["camera0_rgb"]
        h = rgb.shape[0]
        tac = viz.tactile_rgb(f["tactile_combined"])
        tac = cv2.resize(tac, (h, h), interpolation=cv2.INTER_NEAREST)
        images.append(Image.fromarray(np.concatenate([rgb, tac], axis=1)))
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path
