"""The tasks' world: :class:`PhysicsTaskEnv`, a :class:`~exumi_jax.sim.tasks.base.TaskEnv` on
MuJoCo.

What runs under the interface (``reset(seed, **hidden)``, ``step(actions)``, ``info()``,
``privileged()``, ``current_action()``) is :class:`~exumi_jax.sim.physics.world.World`:

- each action (10 Hz, absolute) is one ``World.step(pos, rot, width, 1 / control_hz)``: the
  hand's target and the fingers' servo ramp to it over 50 MuJoCo steps of 2 ms;
- ``tactile_combined`` is the sensor model (the episode renderer of the play data) drawing
  each pad's MuJoCo contacts (:func:`~exumi_jax.sim.physics.contacts.pad_contacts`); the
  ``sim_*`` probe labels are MuJoCo's forces, centre and slip (``PadContact.state``), not the
  gel model's re-solve of them; ``sim_object_id`` is the index of the manipulated object's
  kind (:attr:`PhysicsTaskEnv.manipulated`) in
  :data:`~exumi_jax.sim.physics.objects.OBJECT_KINDS`;
- ``camera0_rgb`` is the wrist camera of the play data (``camera="scene"``, the default: the
  projective :class:`~exumi_jax.sim.scene.WristCamera` drawing the task's :meth:`_scene`, the
  objects where MuJoCo has them), so a frozen encoder pretrained on the play data reads the
  same kind of image here; ``camera="mujoco"`` is MuJoCo's OpenGL render of the scene
  (headless through ``MUJOCO_GL=egl``). Both add Gaussian pixel noise (sigma
  :data:`CAMERA_NOISE` grey levels), the yardstick of the tests' "the camera cannot tell the
  hidden conditions apart";
- ``robot0_eef_pos`` / ``_rot_axis_angle`` are the gripper's actual pose (what the tracker
  measures: it trails the target by ~0.7 mm at 6 cm/s); ``robot0_gripper_width`` is the
  commanded width: the squeeze a demonstration commanded is then what an imitating policy
  commands (the gels' measured gap is ``world.width``, wider by the squeeze that went into
  the gels).

An episode that starts in a grasp starts open around the object and closes on it in
``settle_steps`` control steps inside ``reset`` (not counted as episode steps): fingers placed
inside an object would push it away at once.

Per-episode scene parameters (sizes, colours, positions, joint resistance) are written into the
compiled model by :meth:`PhysicsTaskEnv._configure`, so one compiled scene and one camera
context serve every episode (recompiling costs ~10 ms and a new OpenGL context ~130 ms).

Determinism: the world is deterministic for the same reset and actions, the scene comes from
``default_rng([seed, 0])``, the sensor and camera noise from ``default_rng([seed, 1])`` and the
projective camera's table colours from ``default_rng([seed, 2])``: both cameras see the same
episodes.
"""

from __future__ import annotations

import os

# the wrist camera renders offscreen: MuJoCo's headless OpenGL must be chosen before mujoco is
# first imported (a caller's MUJOCO_GL wins)
os.environ.setdefault("MUJOCO_GL", "egl")

from abc import abstractmethod  # noqa: E402
from typing import Any, ClassVar  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from exumi_jax import geometry  # noqa: E402
from exumi_jax.sim.physics.contacts import PadContact, pad_contacts  # noqa: E402
from exumi_jax.sim.physics.objects import OBJECT_KINDS, ObjectSpec  # noqa: E402
from exumi_jax.sim.physics.scene import PAD_FRICTION  # noqa: E402
from exumi_jax.sim.physics.world import CAMERA_NOISE, World  # noqa: E402
from exumi_jax.sim.scene import WristCamera  # noqa: E402
from exumi_jax.sim.sensor_model import ContactState  # noqa: E402
from exumi_jax.sim.tasks.base import TaskConfig, TaskEnv  # noqa: E402

__all__ = ["PhysicsTaskEnv", "CAMERAS", "CAMERA_NOISE"]

CAMERAS = ("mujoco", "scene")


class PhysicsTaskEnv(TaskEnv):
    """A task on the MuJoCo world. Subclasses set :attr:`name`, :attr:`default_max_steps`,
    :attr:`conditions`, :attr:`objects` and :attr:`manipulated`, and implement :meth:`_reset`,
    :meth:`_status` and :meth:`_scene`; optionally :meth:`_configure` (per-episode model
    parameters) and :meth:`_sense` (task state from the world after each control step).

    ``objects`` is the :class:`ObjectSpec` tuple of the one compiled scene (the same every
    episode: vary what :meth:`_configure` can write); ``manipulated`` is the ``name`` of the
    one the pads handle (its kind is the ``sim_object_id`` label). ``_reset`` sets ``tcp_pos
    (3,)``, ``tcp_rot (3, 3)`` and ``width`` (the commanded start: the grasp) and optionally
    ``start_width`` (the opening at the first instant, m).

    Attributes beyond TaskEnv's: ``world`` (the :class:`World`), ``pads`` (left, right
    :class:`PadContact` of the last control step), ``contacts`` (their sensor-model contacts),
    ``object_id``, ``settle_steps``.
    """

    objects: ClassVar[tuple[ObjectSpec, ...]] = ()
    manipulated: ClassVar[str] = ""
    settle_steps: int = 3  # control steps the reset's grasp takes to close and settle

    def __init__(self, cfg: TaskConfig | None = None, camera: str = "scene"):
        if camera not in CAMERAS:
            raise ValueError(f"camera is one of {CAMERAS}, got {camera!r}")
        held = [o.kind for o in self.objects if o.name == self.manipulated]
        if len(held) != 1:
            raise ValueError(f"{self.name}: manipulated={self.manipulated!r} names no object")
        super().__init__(cfg)
        self.object_id = OBJECT_KINDS.index(held[0])
        self.camera_kind = camera
        self.world = World()
        self.pads: tuple[PadContact, PadContact] = (PadContact(), PadContact())

    def close(self) -> None:
        """Free the MuJoCo camera's OpenGL context."""
        self.world.close()

    def pad_states(self) -> tuple[ContactState, ContactState]:
        """MuJoCo's forces, centre and slip on each pad (the ``sim_*`` labels)."""
        return self.pads[0].state, self.pads[1].state

    def grip_capacity(self) -> float:
        """Tangential load (N) the two pads hold before they slip: friction x normal force."""
        return PAD_FRICTION * sum(max(p.state.normal_n, 0.0) for p in self.pads)

    def touching(self, geom: str) -> tuple[bool, bool]:
        """Whether MuJoCo geom ``geom`` touches the ``(left, right)`` pad now."""
        m, d = self.world.model, self.world.data
        pairs = d.contact.geom[: d.ncon]  # (ncon, 2) geom ids
        mine = (pairs == m.geom(geom).id).any(axis=1)
        left, right = (
            bool((mine & (pairs == m.geom(f"pad_{side}").id).any(axis=1)).any())
            for side in ("left", "right")
        )
        return left, right

    # ------------------------------------------------------------------ subclass hooks
    @abstractmethod
    def _reset(self, hidden: dict[str, Any]) -> None:
        """Draw the scene and the hidden condition from ``self.rng``; set ``tcp_pos``,
        ``tcp_rot``, ``width`` and (optionally) ``start_width``."""

    def _configure(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Write this episode's parameters into the compiled model (after ``World.reset``,
        before the first ``mj_forward``). Every field written must be written every episode."""

    def _sense(self, reset: bool = False) -> None:
        """Update the task's state from the world after a control step (``reset``: after the
        reset's grasp has settled)."""

    @abstractmethod
    def _scene(self):
        """What ``camera="scene"`` draws: ``(obj, obj_pos (3,), obj_rot (3, 3), extras,
        draw_obj)`` with :class:`~exumi_jax.sim.scene.SceneObject` s (``extras``: ``(obj, pos,
        rot)`` tuples; ``draw_obj``: False hides ``obj``). Their ``object_id`` is not read: the
        ``sim_object_id`` label is :attr:`object_id`."""

    # ------------------------------------------------------------------ TaskEnv's hooks
    def _start(self, hidden: dict[str, Any]) -> None:
        if self.camera_kind == "scene":
            # its table colours from a generator of their own: the camera changes no scene draw
            side = (self.cfg.rgb_resolution,) * 2
            self.camera = WristCamera(side, rng=np.random.default_rng([self.seed, 2]))
        self.start_width: float | None = None
        self._reset(hidden)
        start = self.width if self.start_width is None else self.start_width
        w = self.world
        w.reset(self.seed, self.objects, self.tcp_pos, self.tcp_rot, start)
        self._configure(w.model, w.data)
        mujoco.mj_forward(w.model, w.data)
        dt = 1.0 / self.cfg.control_hz
        for _ in range(self.settle_steps):
            w.step(self.tcp_pos, self.tcp_rot, self.width, dt)
        self._read()
        self._sense(reset=True)

    def _act(self, pos: np.ndarray, rot: np.ndarray, width: float) -> None:
        # one World.step per action: the world ramps the hand and the servo to it itself
        self.tcp_pos, self.tcp_rot, self.width = pos, rot, width
        self.world.step(pos, rot, width, 1.0 / self.cfg.control_hz)
        self._read()
        self._sense()

    def _read(self) -> None:
        self.pads = pad_contacts(self.world, (self.left, self.right))
        self.contacts = (self.pads[0].contacts, self.pads[1].contacts)

    def _camera_frame(self) -> np.ndarray:
        if self.camera_kind == "scene":
            obj, obj_pos, obj_rot, extras, draw_obj = self._scene()
            pos, rot = self.world.tcp_pose()
            return self.camera.render(
                pos, rot, self.world.width, obj, obj_pos, obj_rot, self.noise,
                extras=extras, draw_obj=draw_obj,
            )  # fmt: skip
        return self.world.camera(self.cfg.rgb_resolution, self.noise)

    def _observe(self) -> dict[str, np.ndarray]:
        # the renderer's own states (the gel model's re-solve) are not the labels: MuJoCo's are
        combined, _, active = self.renderer.tactile(self.contacts, self.noise)
        rgb = self._camera_frame()
        states = self.pad_states()
        pos, rot = self.world.tcp_pose()
        quat = geometry.mat_to_quat(rot)
        return {
            "camera0_rgb": rgb,
            "tactile_combined": combined,
            "robot0_eef_pos": pos.astype(np.float32),
            "robot0_eef_rot_axis_angle": geometry.quat_to_rotvec(quat).astype(np.float32),
            "robot0_gripper_width": np.array([self.width], np.float32),
            "sim_normal_force": np.array([s.normal_n for s in states], np.float32),
            "sim_tangential_force": np.array([s.tangential_n for s in states], np.float32),
            "sim_contact_center": np.array([s.center_uv for s in states], np.float32),
            "sim_slip": np.array(states[0].slip or states[1].slip),
            "sim_object_id": np.array(self.object_id, np.int32),
            "sim_active": np.array(any(active)),
        }
