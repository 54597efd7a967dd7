"""The MuJoCo world stepped at a control rate: TCP pose and width targets in, state out.

``World.step(tcp_pos, tcp_rot, width, dt)`` moves the mocap target (the hand) from the last
commanded pose to the new one over ``dt`` (linear in position, slerp in rotation, one point per
physics step) and ramps the width actuator's target the same way, calling ``mujoco.mj_step``
``round(dt / timestep)`` times: a 10 Hz control step is 50 physics steps of 2 ms. Ramping
rather than jumping matters: the target moves up to several mm per control step, and a jump
would be one 2 ms step at metres per second for the weld to catch up with.

Determinism: MuJoCo is deterministic on one thread, the same objects give the same XML and
``reset`` clears all of ``MjData`` (the solver's warm start included), so the same ``reset`` and
``step`` calls give the same bytes of ``qpos`` / ``qvel`` (:meth:`World.state_bytes`), whatever
ran before. ``seed`` drives :attr:`World.rng` (sensor and camera noise for the caller), not the
physics.

The gripper starts where ``reset`` puts it, at rest; objects start where their specs put them.
An object that should start in the grasp starts with the gripper open around it and is grasped
in the first control steps (fingers placed inside an object would push it out at once).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import replace

import mujoco
import numpy as np

from exumi_jax.sim.physics.scene import (
    PAD_FRICTION,
    W_MAX,
    ObjectSpec,
    SceneSpec,
    build_scene,
    compile_scene,
    pad_solref,
    pad_spin,
)
from exumi_jax.sim.scene import tcp_rotation

__all__ = ["World", "CAMERA_NOISE"]

CAMERA_NOISE = 2.0  # grey levels, the wrist camera's per-pixel noise (Gaussian sigma)


def _quat(rot: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot, np.float64).ravel())
    return q


MAX_SCENES = 8  # compiled scene structures kept (with their renderers) at once


def _arrays(model: mujoco.MjModel) -> list[str]:
    return [
        k for k in dir(model) if not k.startswith("_") and isinstance(getattr(model, k), np.ndarray)
    ]


def _structure(model: mujoco.MjModel) -> tuple:
    """What must match for one compiled model to be copied into another: names and shapes."""
    return (model.names, tuple((k, getattr(model, k).shape) for k in _arrays(model)))


def _copy_model(src: mujoco.MjModel, dst: mujoco.MjModel) -> None:
    """Every compiled array and statistic of ``src`` into ``dst`` (the same structure)."""
    for k in _arrays(src):
        getattr(dst, k)[...] = getattr(src, k)
    for k in ("center", "extent", "meaninertia", "meanmass", "meansize"):
        setattr(dst.stat, k, getattr(src.stat, k))


class World:
    """The table, the exUMI gripper and a few catalogue objects in MuJoCo.

    Attributes (after :meth:`reset`):
      model, data: MuJoCo's ``MjModel`` / ``MjData``.
      spec: the :class:`~exumi_jax.sim.physics.scene.SceneSpec` it was built from.
      geom_object: MuJoCo geom id -> the :class:`ObjectSpec` it belongs to.
      rng: ``np.random.default_rng(seed)``, for the caller's sensor and camera noise.
      pad_geoms, pad_sites: the ``(left, right)`` gels' geom ids and image-frame site ids.
      time: simulated seconds since the reset.
    """

    def __init__(self) -> None:
        self.spec: SceneSpec | None = None
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self._renderers: dict[int, mujoco.Renderer] = {}
        # compiled scenes by structure, each with its data and camera renderers (see reset)
        self._slots: dict[tuple, tuple[mujoco.MjModel, mujoco.MjData, dict]] = {}

    # ------------------------------------------------------------------ episode
    def reset(
        self,
        seed: int,
        objects: Sequence[ObjectSpec] = (),
        tcp_pos: Sequence[float] = (0.0, 0.0, 0.15),
        tcp_rot: np.ndarray | None = None,
        width: float = W_MAX,
    ) -> None:
        """Start an episode: ``objects`` where their specs put them, the gripper at rest at
        ``(tcp_pos (3,) m, tcp_rot (3, 3))`` (default top-down) opened to ``width`` m."""
        spec = build_scene(list(objects))
        if spec != self.spec:  # the XML and the objects' specs (compile_scene reads both)
            self._load(compile_scene(spec))
            self.spec = spec
        m, d = self.model, self.data
        # geom id -> the object it belongs to (the pads' readers need its compliance)
        self.geom_object = {
            m.geom(g).id: o
            for o, group in zip(spec.objects, spec.geoms, strict=True)
            for g in group
        }
        mujoco.mj_resetData(m, d)
        self.rng = np.random.default_rng(seed)
        # the ids the per-frame readers use, looked up once per episode
        self.pad_geoms = (m.geom("pad_left").id, m.geom("pad_right").id)
        self.pad_sites = (m.site("pad_left").id, m.site("pad_right").id)
        self._wrist = m.joint("wrist").qposadr[0]
        self._fingers = (m.joint("finger_left").qposadr[0], m.joint("finger_right").qposadr[0])
        pos = np.asarray(tcp_pos, np.float64)
        quat = _quat(tcp_rotation(0.0, 0.0) if tcp_rot is None else tcp_rot)
        width = float(np.clip(width, 0.0, W_MAX))
        d.qpos[self._wrist : self._wrist + 3] = pos
        d.qpos[self._wrist + 3 : self._wrist + 7] = quat
        d.mocap_pos[0], d.mocap_quat[0] = pos, quat
        for adr in self._fingers:
            d.qpos[adr] = width / 2
        d.ctrl[:] = width / 2
        mujoco.mj_forward(m, d)

    def _load(self, model: mujoco.MjModel) -> None:
        """Make ``model`` the world's. A scene of the same structure as one compiled before (the
        same bodies, geoms and names: the same object kinds, other sizes, masses or places) is
        copied into that one's arrays, so its camera renderers (an OpenGL context each, ~0.3 s
        to create) serve it; the copy is every array MuJoCo compiled, so the result is the
        compiled model's, bytes for bytes."""
        key = _structure(model)
        slot = self._slots.get(key)
        if slot is None:
            if len(self._slots) >= MAX_SCENES:  # the oldest goes, with its renderers
                _, _, renderers = self._slots.pop(next(iter(self._slots)))
                for r in renderers.values():
                    r.close()
            slot = self._slots[key] = (model, mujoco.MjData(model), {})
        else:
            _copy_model(model, slot[0])
        self.model, self.data, self._renderers = slot

    def set_pad_contact(
        self, name: str, compliance: float | None = None, friction: float | None = None
    ) -> None:
        """This episode's gel contact with object ``name`` (after :meth:`reset`): its
        ``compliance`` (the pads' pairs ``(1 - compliance) x`` as stiff, and what
        :func:`~exumi_jax.sim.physics.contacts.pad_contacts` reads) and / or the gels'
        Coulomb ``friction`` against it. Written into the compiled model, so without
        recompiling (a new camera context) every episode; they stay there until the next
        :meth:`reset` that recompiles, so a caller that sets them must set them every episode."""
        m = self.model
        i = next((k for k, o in enumerate(self.spec.objects) if o.name == name), None)
        if i is None:
            raise ValueError(f"no object {name!r} in this scene")
        o = self.spec.objects[i]
        c = o.compliance if compliance is None else float(compliance)
        mu = friction if friction is not None else o.pad_friction
        mu = PAD_FRICTION if mu is None else float(mu)
        edited = replace(o, compliance=c, pad_friction=mu)  # validates both
        for geom in self.spec.geoms[i]:
            self.geom_object[m.geom(geom).id] = edited
            for pad in ("pad_left", "pad_right"):
                pair = m.pair(f"{pad}:{geom}").id
                m.pair_solref[pair] = pad_solref(m, pair, c)
                m.pair_friction[pair, :3] = (mu, mu, pad_spin(mu))

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    @property
    def time(self) -> float:
        return float(self.data.time)

    def step(self, tcp_pos: Sequence[float], tcp_rot: np.ndarray, width: float, dt: float) -> None:
        """Move the hand to ``(tcp_pos (3,) m, tcp_rot (3, 3))`` and the width target to
        ``width`` m over ``dt`` s, in ``round(dt / timestep)`` physics steps (at least one)."""
        m, d = self.model, self.data
        n = max(int(round(dt / m.opt.timestep)), 1)
        p0, q0, w0 = d.mocap_pos[0].copy(), d.mocap_quat[0].copy(), 2 * float(d.ctrl[0])
        p1 = np.asarray(tcp_pos, np.float64)
        q1 = _quat(tcp_rot)
        if np.dot(q0, q1) < 0:  # the short way round
            q1 = -q1
        w1 = float(np.clip(width, 0.0, W_MAX))
        turn = np.zeros(3)
        mujoco.mju_subQuat(turn, q1, q0)  # q1 = q0 * exp(turn): local-frame rotation vector
        # every physics step's targets first (s = k / n, k = 1 .. n), then only the steps
        s = np.arange(1, n + 1) / n
        pos = p0 + s[:, None] * (p1 - p0)
        ctrl = ((w0 + s * (w1 - w0)) / 2).tolist()
        quat = np.empty((n, 4))
        quat[:] = q0
        integrate = mujoco.mju_quatIntegrate
        for k, sk in enumerate(s.tolist()):
            integrate(quat[k], turn, sk)
        mocap_pos, mocap_quat, actuators, step = d.mocap_pos, d.mocap_quat, d.ctrl, mujoco.mj_step
        for k in range(n):
            mocap_pos[0] = pos[k]
            mocap_quat[0] = quat[k]
            actuators[:] = ctrl[k]
            step(m, d)

    def camera(self, size: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """The wrist camera's view ``(size, size, 3)`` uint8 RGB, rendered by MuJoCo (OpenGL:
        headless, set ``MUJOCO_GL=egl`` before ``mujoco`` is first imported); with ``rng``, plus
        Gaussian pixel noise of :data:`CAMERA_NOISE` grey levels drawn from it."""
        renderer = self._renderers.get(size)
        if renderer is None:
            try:
                renderer = mujoco.Renderer(self.model, size, size)
            except Exception as e:  # no OpenGL for MuJoCo's backend on this machine
                gl = os.environ.get("MUJOCO_GL", "")
                raise RuntimeError(
                    f"MuJoCo cannot render the wrist camera offscreen (MUJOCO_GL={gl!r}): {e}. "
                    "Install EGL and Mesa's software OpenGL (Debian: apt-get install libegl1 "
                    "libgl1-mesa-dri), or set MUJOCO_GL=osmesa with libosmesa6"
                ) from e
            self._renderers[size] = renderer
        renderer.update_scene(self.data, camera="wrist")
        img = renderer.render()
        if rng is None:
            return img
        noise = rng.standard_normal(img.shape, dtype=np.float32) * np.float32(CAMERA_NOISE)
        return np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)

    def close(self) -> None:
        """Free the camera renderers (their OpenGL contexts) of every scene kept."""
        for _, _, renderers in self._slots.values():
            for renderer in renderers.values():
                renderer.close()
            renderers.clear()

    # ------------------------------------------------------------------ state
    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The gripper's actual TCP ``(pos (3,) m, rot (3, 3))``, world. It follows the target
        through the hand's weld: 0.6 mm behind at 5 cm/s, and yields a little under loads."""
        b = self.data.body("wrist")
        return b.xpos.copy(), b.xmat.reshape(3, 3).copy()

    def target_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The commanded TCP ``(pos (3,) m, rot (3, 3))`` (the mocap target)."""
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, self.data.mocap_quat[0])
        return self.data.mocap_pos[0].copy(), rot.reshape(3, 3)

    @property
    def width(self) -> float:
        """Gap between the two gels, m."""
        return float(sum(self.data.qpos[a] for a in self._fingers))

    @property
    def grip_force(self) -> float:
        """The fingers' squeeze, N (positive closing: the mean of the two servos' push)."""
        return float(-self.data.actuator_force.mean())

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Body ``name``'s ``(pos (3,) m, rot (3, 3))``, world (a knob: its drawer; a cap: it)."""
        b = self.data.body(name)
        return b.xpos.copy(), b.xmat.reshape(3, 3).copy()

    def object_velocity(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Body ``name``'s ``(linear (3,) m/s, angular (3,) rad/s)`` velocity at its frame's
        origin, world."""
        vel = np.zeros(6)  # (angular, linear)
        mujoco.mj_objectVelocity(
            self.model, self.data, mujoco.mjtObj.mjOBJ_XBODY, self.model.body(name).id, vel, 0
        )
        return vel[3:].copy(), vel[:3].copy()

    def joint_position(self, name: str) -> float:
        """A knob's drawer opening (m) or a cap's turn (rad, about the bottle's +z)."""
        return float(self.data.qpos[self.model.joint(name).qposadr[0]])

    def state_bytes(self) -> bytes:
        """``qpos`` and ``qvel`` as raw bytes (for determinism checks)."""
        return self.data.qpos.tobytes() + self.data.qvel.tobytes()
