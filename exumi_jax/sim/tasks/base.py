"""Closed-loop tactile tasks on the synthetic world: the environment interface they share.

A task is a scene (fixtures + one graspable object), a hidden condition that the wrist camera
cannot see but the pads can feel, and a success criterion. Control runs at ``control_hz``
(10 Hz): each action is the *absolute* target of the next control step, in the world frame,

    action (10,) = TCP position (3, m) + rot6d of the TCP rotation (6, rows, UMI) + width (1, m)

and the physics runs ``substeps`` times per control step between the current pose and the
target (linear in position and width, slerp in rotation). Observations are rendered once per
control step, with the same renderer, sensor model and camera as the play data, and carry the
dataset schema's keys, so a demonstration is written with the same store as every dataset:

| key | shape | meaning |
|---|---|---|
| ``camera0_rgb`` | (S, S, 3) uint8 | wrist camera |
| ``tactile_combined`` | (R, R, 3) uint8 | both pads, left \\| right, 3-channel representation |
| ``robot0_eef_pos`` | (3,) float32 | TCP position, world, m |
| ``robot0_eef_rot_axis_angle`` | (3,) float32 | TCP rotation, world, axis-angle, rad |
| ``robot0_gripper_width`` | (1,) float32 | m |
| ``sim_normal_force`` ... | | the probes' ground truth, as in :mod:`exumi_jax.sim.synthetic` |

``reset(seed, **hidden) -> obs`` is deterministic for ``seed``; keyword overrides fix the
hidden condition (``PullDrawer(...).reset(3, load="heavy")``) for tests and analysis.
``step(actions (k, 10) or (10,)) -> (obs, done, info)`` executes the actions in order and stops
early when the episode ends; ``info`` holds ``success``, ``reason``, ``steps`` and the task's
privileged state (for experts and analysis only: a policy must not read it).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from exumi_jax import geometry
from exumi_jax.sim.scene import SceneObject, WristCamera
from exumi_jax.sim.sensor_model import Contact, ContactState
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


@dataclass
class TaskConfig:
    """Environment settings shared by every task.

    Attributes:
      tactile_resolution: side of ``tactile_combined``, px (the tactile encoder's resolution).
      rgb_resolution: side of ``camera0_rgb``, px (the policy's image size).
      control_hz: control (= observation) rate, Hz.
      substeps: physics steps per control step.
      max_steps: control steps before a time-out; 0 = the task's own default.
      calibration: a 9DTact sensor directory; empty = the shipped real sensor.
    """

    tactile_resolution: int = 32
    rgb_resolution: int = 64
    control_hz: float = 10.0
    substeps: int = 3
    max_steps: int = 0
    calibration: str = ""

    def __post_init__(self) -> None:
        p = []
        if self.tactile_resolution < 8 or self.rgb_resolution < 8:
            p.append("tactile_resolution and rgb_resolution must be >= 8 px")
        if not 1 <= self.control_hz <= 100:
            p.append(f"control_hz must be in [1, 100], got {self.control_hz}")
        if self.substeps < 1 or self.max_steps < 0:
            p.append("substeps must be >= 1 and max_steps >= 0")
        if p:
            raise ValueError("invalid task config: " + "; ".join(p))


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
    and implement :meth:`_reset`, :meth:`_physics`, :meth:`_status` and :meth:`_scene`.

    Subclass state the base class reads: ``tcp_pos (3,)``, ``tcp_rot (3, 3)``, ``width`` and
    ``contacts`` (left, right :class:`Contact` or None, set by every physics step).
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
        self.dt = 1.0 / (self.cfg.control_hz * self.cfg.substeps)
        self.max_steps = self.cfg.max_steps or self.default_max_steps
        self.seed: int | None = None

    # ------------------------------------------------------------------ the interface
    def reset(self, seed: int, **hidden: Any) -> dict[str, np.ndarray]:
        """Start episode ``seed`` (deterministic); ``hidden`` fixes the hidden condition."""
        self.seed = int(seed)
        self.rng = np.random.default_rng([self.seed, 0])  # the scene
        self.noise = np.random.default_rng([self.seed, 1])  # sensor and camera noise
        self.camera = WristCamera((self.cfg.rgb_resolution,) * 2, rng=self.rng)
        self.contacts: tuple[Contact | None, Contact | None] = (None, None)
        self.steps, self.done, self.success, self.reason = 0, False, False, ""
        self._reset(hidden)
        self._physics(self.tcp_pos, self.tcp_rot, self.width, 0.0)
        return self._observe()

    def step(self, actions: np.ndarray) -> tuple[dict[str, np.ndarray], bool, dict[str, Any]]:
        """Execute ``actions (k, 10)`` (or one ``(10,)``) at the control rate; stops early when
        the episode ends. Returns the last observation, ``done`` and ``info``."""
        if self.seed is None:
            raise RuntimeError(f"{self.name}: call reset(seed) before step()")
        if self.done:
            raise RuntimeError(f"{self.name}: the episode has ended ({self.reason}); reset it")
        actions = np.asarray(actions, np.float64)
        actions = actions[None] if actions.ndim == 1 else actions
        obs = None
        for action in actions:
            pos, rot, width = decode_action(action)
            self._move(pos, rot, float(np.clip(width, 0.0, W_MAX)))
            self.steps += 1
            ended = self._status()
            if ended is not None:
                self.done, (self.success, self.reason) = True, ended
            elif self.steps >= self.max_steps:
                self.done, self.success, self.reason = True, False, "time out"
            obs = self._observe()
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
        """The action that holds the current pose and width."""
        return encode_action(self.tcp_pos, self.tcp_rot, self.width)

    # ------------------------------------------------------------------ subclass hooks
    @abstractmethod
    def _reset(self, hidden: dict[str, Any]) -> None:
        """Draw the scene and the hidden condition from ``self.rng``; set the TCP state."""

    @abstractmethod
    def _physics(self, pos: np.ndarray, rot: np.ndarray, width: float, dt: float) -> None:
        """Advance by ``dt`` s with the TCP at ``(pos, rot, width)``; set ``self.contacts``."""

    @abstractmethod
    def _status(self) -> tuple[bool, str] | None:
        """``(success, reason)`` once the episode has ended, else None."""

    @abstractmethod
    def _scene(self) -> tuple[SceneObject, np.ndarray, np.ndarray, tuple, bool]:
        """What the camera draws: ``(obj, obj_pos, obj_rot, extras, draw_obj)``."""

    def privileged(self) -> dict[str, Any]:
        """The task's hidden state (experts and analysis only)."""
        return {}

    # ------------------------------------------------------------------ helpers
    def _move(self, pos: np.ndarray, rot: np.ndarray, width: float) -> None:
        n = self.cfg.substeps
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([self.tcp_rot, rot])))
        p0, w0 = self.tcp_pos.copy(), self.width
        for k in range(1, n + 1):
            s = k / n
            self.tcp_pos = p0 + s * (pos - p0)
            self.tcp_rot = slerp([s]).as_matrix()[0]
            self.width = w0 + s * (width - w0)
            self._physics(self.tcp_pos, self.tcp_rot, self.width, self.dt)
            if self._status() is not None:
                break

    def pad_states(self) -> tuple[ContactState, ContactState]:
        """Forces and slip of the current contacts (the gel model, without rendering)."""
        out = []
        for model, c in ((self.left, self.contacts[0]), (self.right, self.contacts[1])):
            out.append(model.solve(c)[1] if c is not None else ContactState())
        return out[0], out[1]

    def grip_capacity(self) -> float:
        """Tangential load (N) the two pads hold before they slip: friction x normal force."""
        fl, fr = self.pad_states()
        return self.left.gel.friction * (fl.normal_n + fr.normal_n)

    def _observe(self) -> dict[str, np.ndarray]:
        combined, states, active = self.renderer.tactile(self.contacts, self.noise)
        obj, obj_pos, obj_rot, extras, draw_obj = self._scene()
        rgb = self.camera.render(
            self.tcp_pos, self.tcp_rot, self.width, obj, obj_pos, obj_rot, self.noise,
            extras=extras, draw_obj=draw_obj,
        )  # fmt: skip
        quat = geometry.mat_to_quat(self.tcp_rot)
        return {
            "camera0_rgb": rgb,
            "tactile_combined": combined,
            "robot0_eef_pos": self.tcp_pos.astype(np.float32),
            "robot0_eef_rot_axis_angle": geometry.quat_to_rotvec(quat).astype(np.float32),
            "robot0_gripper_width": np.array([self.width], np.float32),
            "sim_normal_force": np.array([s.normal_n for s in states], np.float32),
            "sim_tangential_force": np.array([s.tangential_n for s in states], np.float32),
            "sim_contact_center": np.array([s.center_uv for s in states], np.float32),
            "sim_slip": np.array(states[0].slip or states[1].slip),
            "sim_object_id": np.array(obj.object_id, np.int32),
            "sim_active": np.array(any(active)),
        }
