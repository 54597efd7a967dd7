"""Closed-loop tactile tasks: the environment interface, the action and the observations.

A task is a scene (fixtures + the object the pads manipulate), a hidden condition that the
wrist camera cannot see but the pads can feel, and a success criterion. Control runs at
``control_hz`` (10 Hz): each action is the *absolute* target of the next control step, in the
world frame,

    action (10,) = TCP position (3, m) + rot6d of the TCP rotation (6, rows, UMI) + width (1, m)

Observations are rendered once per control step, with the sensor model of the play data, and
carry the dataset schema's keys, so a demonstration is written with the same store as every
dataset:

| key | shape | meaning |
|---|---|---|
| ``camera0_rgb`` | (S, S, 3) uint8 | wrist camera |
| ``tactile_combined`` | (R, R, 3) uint8 | both pads, left \\| right, 3-channel representation |
| ``robot0_eef_pos`` | (3,) float32 | TCP position, world, m |
| ``robot0_eef_rot_axis_angle`` | (3,) float32 | TCP rotation, world, axis-angle, rad |
| ``robot0_gripper_width`` | (1,) float32 | m |
| ``sim_normal_force`` ... | | the probes' ground truth, as in :mod:`exumi_jax.sim.synthetic` |

``reset(seed, **hidden) -> obs`` is deterministic for ``seed``; keyword overrides fix the
hidden condition (``make_task("pull_drawer").reset(3, load="heavy")``) for tests and analysis.
``step(actions (k, 10) or (10,)) -> (obs, done, info)`` executes the actions in order and stops
early when the episode ends; ``info`` holds ``success``, ``reason``, ``steps`` and the task's
privileged state (for experts and analysis only: a policy must not read it).

The tasks themselves run on MuJoCo (:class:`~exumi_jax.sim.tasks.physics_env.PhysicsTaskEnv`);
this module imports no physics, so the deployment side (:mod:`exumi_jax.sim.robot`) and the
configs depend on the interface alone.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, ClassVar

import numpy as np

from exumi_jax import geometry
from exumi_jax.sim.synthetic import EpisodeRenderer, SyntheticConfig

__all__ = [
    "TaskConfig",
    "TaskEnv",
    "encode_action",
    "decode_action",
    "W_MAX",
    "OBS_KEYS",
]

W_MAX = 0.1  # m, widest gripper opening
OBS_KEYS = (
    "camera0_rgb",
    "tactile_combined",
    "robot0_eef_pos",
    "robot0_eef_rot_axis_angle",
    "robot0_gripper_width",
)
# keys a recorded TaskConfig may hold that these tasks no longer have: what each one means
RETIRED = {
    "substeps": "it was recorded by the hand-written-physics tasks, which the MuJoCo tasks of "
    "the same names replaced (other physics; put_ball another hidden condition): collect the "
    "demonstrations again (python -m experiments.collect_demos) and train on those",
}


@dataclass
class TaskConfig:
    """Environment settings shared by every task.

    Attributes:
      tactile_resolution: side of ``tactile_combined``, px (the tactile encoder's resolution).
      rgb_resolution: side of ``camera0_rgb``, px (the policy's image size).
      control_hz: control (= observation) rate, Hz; each action is one control period.
      max_steps: control steps before a time-out; 0 = the task's own default.
      calibration: a 9DTact sensor directory; empty = the shipped real sensor.
    """

    tactile_resolution: int = 32
    rgb_resolution: int = 64
    control_hz: float = 10.0
    max_steps: int = 0
    calibration: str = ""

    def __post_init__(self) -> None:
        p = []
        if self.tactile_resolution < 8 or self.rgb_resolution < 8:
            p.append("tactile_resolution and rgb_resolution must be >= 8 px")
        if not 1 <= self.control_hz <= 100:
            p.append(f"control_hz must be in [1, 100], got {self.control_hz}")
        if self.max_steps < 0:
            p.append("max_steps must be >= 0")
        if p:
            raise ValueError("invalid task config: " + "; ".join(p))

    @classmethod
    def from_record(cls, record: Mapping[str, Any], source: str) -> TaskConfig:
        """The config a dataset's ``task_config`` or a run's ``env`` recorded. A retired key
        (:data:`RETIRED`) or an unknown one is an error that names ``source`` and the key:
        data of other tasks must not pass for these tasks' data."""
        retired = sorted(set(record) & set(RETIRED))
        if retired:
            why = "; ".join(f"{k!r}: {RETIRED[k]}" for k in retired)
            raise ValueError(f"{source}: its task config holds {why}")
        unknown = sorted(set(record) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"{source}: unknown task config key(s) {unknown}")
        return cls(**record)


def encode_action(pos: np.ndarray, rot: np.ndarray, width: float) -> np.ndarray:
    """``(pos (3,) m, rot (3, 3), width m) -> (10,)`` float32 absolute action."""
    return np.concatenate([pos, geometry.mat_to_rot6d(rot), [width]]).astype(np.float32)


def decode_action(action: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """``(10,) -> (pos (3,), rot (3, 3), width)``; rot6d is orthonormalised (Gram-Schmidt)."""
    a = np.asarray(action, np.float64)
    if a.shape != (10,) or not np.all(np.isfinite(a)):
        raise ValueError(f"an action is (10,) finite floats (pos, rot6d, width), got {a}")
    return a[:3].copy(), geometry.rot6d_to_mat(a[3:9]), float(a[9])


class TaskEnv(ABC):
    """One task. Subclasses set :attr:`name`, :attr:`default_max_steps`, :attr:`conditions`
    and implement :meth:`_start`, :meth:`_act`, :meth:`_status` and :meth:`_observe`.

    State every task keeps (what the experts, ``current_action`` and the random floor read):
    ``tcp_pos (3,)`` m, ``tcp_rot (3, 3)`` and ``width`` m, the commanded target of the last
    control step (the reset's grasp before the first); ``steps``, ``done``, ``success``,
    ``reason``; ``rng`` (the scene's draws) and ``noise`` (sensor and camera noise), both from
    the episode's seed. ``renderer`` is the tactile sensor model (``left``, ``right``: each
    pad's) that draws ``tactile_combined``.
    """

    name: ClassVar[str] = ""
    default_max_steps: ClassVar[int] = 60
    # two named hidden conditions (keyword overrides of reset) that the camera cannot tell apart
    conditions: ClassVar[dict[str, dict[str, Any]]] = {}

    def __init__(self, cfg: TaskConfig | None = None):
        self.cfg = cfg or TaskConfig()
        self.renderer = EpisodeRenderer(
            SyntheticConfig(
                resolution=self.cfg.tactile_resolution,
                rgb_resolution=self.cfg.rgb_resolution,
                fps=self.cfg.control_hz,
                calibration=self.cfg.calibration,
            )
        )
        self.left, self.right = self.renderer.left, self.renderer.right
        self.max_steps = self.cfg.max_steps or self.default_max_steps
        self.seed: int | None = None

    # ------------------------------------------------------------------ the interface
    def reset(self, seed: int, **hidden: Any) -> dict[str, np.ndarray]:
        """Start episode ``seed`` (deterministic); ``hidden`` fixes the hidden condition."""
        self.seed = int(seed)
        self.rng = np.random.default_rng([self.seed, 0])  # the scene
        self.noise = np.random.default_rng([self.seed, 1])  # sensor and camera noise
        self.steps, self.done, self.success, self.reason = 0, False, False, ""
        self._start(dict(hidden))
        return self._observe()

    def step(
        self, actions: np.ndarray, observe: bool = True
    ) -> tuple[dict[str, np.ndarray] | None, bool, dict[str, Any]]:
        """Execute ``actions (k, 10)`` (or one ``(10,)``) at the control rate; stops early when
        the episode ends. Returns the last observation, ``done`` and ``info``.

        ``observe=False`` renders nothing and returns None for the observation (half a step's
        cost): for controllers that act on the task's state alone (the scripted experts, the
        random floor). The physics is the same either way; the sensor and camera noise is not
        drawn, so a later observation of the episode differs from a fully observed one's."""
        if self.seed is None:
            raise RuntimeError(f"{self.name}: call reset(seed) before step()")
        if self.done:
            raise RuntimeError(f"{self.name}: the episode has ended ({self.reason}); reset it")
        actions = np.asarray(actions, np.float64)
        actions = actions[None] if actions.ndim == 1 else actions
        obs = None
        for action in actions:
            pos, rot, width = decode_action(action)
            self._act(pos, rot, float(np.clip(width, 0.0, W_MAX)))
            self.steps += 1
            ended = self._status()
            if ended is not None:
                self.done, (self.success, self.reason) = True, ended
            elif self.steps >= self.max_steps:
                self.done, self.success, self.reason = True, False, "time out"
            obs = self._observe() if observe else None
            if self.done:
                break
        return obs, self.done, self.info()

    def info(self) -> dict[str, Any]:
        return {
            "success": self.success,
            "reason": self.reason,
            "steps": self.steps,
            **self.privileged(),
        }

    def current_action(self) -> np.ndarray:
        """The action that holds the current target pose and width."""
        return encode_action(self.tcp_pos, self.tcp_rot, self.width)

    def privileged(self) -> dict[str, Any]:
        """The task's hidden state (experts and analysis only)."""
        return {}

    # ------------------------------------------------------------------ subclass hooks
    @abstractmethod
    def _start(self, hidden: dict[str, Any]) -> None:
        """Draw the scene and the hidden condition from ``self.rng`` (``hidden`` fixes it; an
        unknown key is a ValueError naming the task's conditions) and bring the world to the
        episode's first instant; set ``tcp_pos``, ``tcp_rot`` and ``width``."""

    @abstractmethod
    def _act(self, pos: np.ndarray, rot: np.ndarray, width: float) -> None:
        """One control period with the target ``(pos (3,) m, rot (3, 3), width m)``; set
        ``tcp_pos``, ``tcp_rot`` and ``width`` to it."""

    @abstractmethod
    def _status(self) -> tuple[bool, str] | None:
        """``(success, reason)`` once the episode has ended, else None."""

    @abstractmethod
    def _observe(self) -> dict[str, np.ndarray]:
        """The observation of now: :data:`OBS_KEYS` and the ``sim_*`` labels."""
