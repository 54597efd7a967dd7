"""Scripted play with one object: motion primitives and the contact physics that follows.

The script and the simulation run together: each primitive (approach, grasp, lift, drag,
twist, squeeze, slide, poke, release, wander) is planned from the *simulated* state (where the
object really is after being pushed or dragged), turned into minimum-jerk TCP and width
trajectories, and stepped frame by frame. Contact is never scripted: it follows from the
geometry of the fingers (TCP pose + width, i.e. the actions) and the object, so closing the
gripper on an object starts contact and opening it ends it.

Per frame the simulator yields a :class:`FrameState`: TCP pose, width, object pose and the two
pad :class:`~exumi_jax.sim.sensor_model.Contact` descriptions (left, right), with tangential
loads from gravity (object lifted), table friction (object dragged or twisted on the table)
or rubbing (sliding the pads over a fixed object). Slip reported by the gel model moves the
object in the grip.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from exumi_jax.sim.scene import PAD_HALF, SceneObject, object_rotation, pad_contact, tcp_rotation
from exumi_jax.sim.sensor_model import Contact, ContactState

__all__ = ["FrameState", "PlaySimulator"]

GRAVITY = 9.81
SLIP_SPEED = 0.01  # m/s an object creeps in the grip while the load exceeds friction


@dataclass
class FrameState:
    """Everything one frame needs for rendering and labels (world frame, metres)."""

    tcp_pos: np.ndarray
    tcp_rot: np.ndarray
    width: float
    obj_pos: np.ndarray
    obj_rot: np.ndarray
    contacts: tuple[Contact | None, Contact | None]
    primitive: str


@dataclass
class _Target:
    pos: np.ndarray
    yaw: float
    tilt: float
    width: float


def _minjerk(s: np.ndarray) -> np.ndarray:
    return 10 * s**3 - 15 * s**4 + 6 * s**5


class PlaySimulator:
    """Runs a play (``mode="play"``) or pick-and-place (``mode="task"``) script.

    Args:
      obj: the object on the table.
      rng: drives every random choice (deterministic for a seed).
      fps: frame rate, Hz.
      duration: target episode length, s (the last primitive finishes, then the gripper
        opens and retreats).
      mode: ``"play"`` (contact-rich) or ``"task"`` (mostly free-space motion).
      w_max: widest opening, m.
    """

    def __init__(
        self,
        obj: SceneObject,
        rng: np.random.Generator,
        fps: float = 30.0,
        duration: float = 8.0,
        mode: str = "play",
        w_max: float = 0.1,
    ):
        if mode not in ("play", "task"):
            raise ValueError(f"mode must be 'play' or 'task', got {mode!r}")
        self.obj, self.rng, self.fps, self.duration, self.mode = obj, rng, fps, duration, mode
        self.w_max = w_max
        self.obj_pos = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), obj.rest_height])
        self.obj_rot = object_rotation(obj)
        yaw = float(obj.yaw + rng.normal(0, 0.2))
        start = self.obj_pos + np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.08, 0.08), 0.15])
        self.cur = _Target(start, yaw, 0.0, w_max)
        self.held = False
        self.allow_attach = False
        self.r_rel = np.zeros(3)  # object centre in the TCP frame while held
        self.rot_rel = np.eye(3)
        self.rel_angle = 0.0  # object rotation on the pads from torsional slip, rad
        self.frames = 0
        self._prev_obj_in_tcp: np.ndarray | None = None
        self._prev_obj_world = self.obj_pos.copy()
        self._prev_tilt = 0.0
        self._last_states: tuple[ContactState, ContactState] | None = None

    # ------------------------------------------------------------------ planning helpers
    @property
    def a(self) -> float:
        return self.obj.half_width

    def _squeeze_width(self, gel_depth_mm: float) -> float:
        total = gel_depth_mm / max(1.0 - self.obj.compliance, 1e-3)
        return 2 * self.a - 2 * total * 1e-3

    def _grasp_pose_pos(self, yaw: float, r_y: float, r_z: float) -> np.ndarray:
        rot = tcp_rotation(yaw, 0.0)
        return self.obj_pos - rot @ np.array([0.0, r_y, r_z])

    def _dur(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))

    # ------------------------------------------------------------------ primitives
    def _go(
        self, dur: float, name: str, pos=None, yaw=None, tilt=None, width=None
    ) -> Iterator[FrameState]:
        a = self.cur
        b = _Target(
            a.pos if pos is None else np.asarray(pos, np.float64),
            a.yaw if yaw is None else float(yaw),
            a.tilt if tilt is None else float(tilt),
            a.width if width is None else float(np.clip(width, 0.0, self.w_max)),
        )
        n = max(int(round(dur * self.fps)), 1)
        for k in range(1, n + 1):
            s = float(_minjerk(np.asarray(k / n)))
            t = _Target(
                a.pos + s * (b.pos - a.pos),
                a.yaw + s * (b.yaw - a.yaw),
                a.tilt + s * (b.tilt - a.tilt),
                a.width + s * (b.width - a.width),
            )
            yield self._step(t, name)
        self.cur = b

    def _hold(self, dur: float, name: str = "hold") -> Iterator[FrameState]:
        yield from self._go(dur, name)

    def approach(self) -> Iterator[FrameState]:
        yaw = float(self.obj.yaw + self.rng.normal(0, 0.15))
        r_y = self.rng.uniform(-0.004, 0.004)
        r_z = self.rng.uniform(-0.005, 0.005)
        w_open = min(self.w_max, 2 * self.a + self.rng.uniform(0.01, 0.025))
        grasp = self._grasp_pose_pos(yaw, r_y, r_z)
        above = grasp + np.array([0, 0, self.rng.uniform(0.02, 0.05)])
        yield from self._go(
            self._dur(0.2, 0.4), "approach", pos=above, yaw=yaw, tilt=0.0, width=w_open
        )
        yield from self._go(self._dur(0.2, 0.4), "approach", pos=grasp)

    def grasp(self, light: bool = False) -> Iterator[FrameState]:
        depth = self.rng.uniform(0.5, 0.8) if light else self.rng.uniform(0.5, 1.4)
        self.allow_attach = not light
        yield from self._go(self._dur(0.25, 0.5), "grasp", width=self._squeeze_width(depth))
        yield from self._hold(self._dur(0.1, 0.3))

    def lift(self) -> Iterator[FrameState]:
        up = self.cur.pos + np.array([0, 0, self.rng.uniform(0.03, 0.08)])
        down = self.cur.pos.copy()
        yield from self._go(self._dur(0.5, 1.0), "lift", pos=up)
        yield from self._hold(self._dur(0.2, 0.6))
        yield from self._go(self._dur(0.5, 0.9), "place", pos=down)

    def drag(self) -> Iterator[FrameState]:
        ang = self.rng.uniform(-np.pi, np.pi)
        dist = self.rng.uniform(0.03, 0.08)
        target = self.cur.pos + dist * np.array([np.cos(ang), np.sin(ang), 0.0])
        yield from self._go(self._dur(0.7, 1.4), "drag", pos=target)

    def twist(self) -> Iterator[FrameState]:
        amount = self.rng.choice([-1, 1]) * self.rng.uniform(0.15, 0.5)
        yield from self._go(self._dur(0.4, 0.9), "twist", tilt=self.cur.tilt + amount)
        yield from self._go(self._dur(0.4, 0.9), "twist", tilt=0.0)

    def squeeze(self) -> Iterator[FrameState]:
        yield from self._go(
            self._dur(0.3, 0.6), "squeeze", width=self._squeeze_width(self.rng.uniform(0.5, 1.5))
        )
        yield from self._hold(self._dur(0.1, 0.4))

    def release(self) -> Iterator[FrameState]:
        self.allow_attach = False
        w_open = min(self.w_max, 2 * self.a + self.rng.uniform(0.01, 0.025))
        yield from self._go(self._dur(0.2, 0.4), "release", width=w_open)

    def retreat(self) -> Iterator[FrameState]:
        yield from self._go(
            self._dur(0.2, 0.4), "retreat", pos=self.cur.pos + np.array([0, 0, 0.03])
        )

    def slide(self) -> Iterator[FrameState]:
        """Pinch lightly and rub the pads across the (fixed) object."""
        yield from self.approach()
        yield from self.grasp(light=True)
        rot = tcp_rotation(self.cur.yaw, self.cur.tilt)
        offset = rot @ np.array(
            [0.0, self.rng.choice([-1, 1]) * self.rng.uniform(0.006, 0.012), 0.0]
        )
        yield from self._go(self._dur(0.5, 1.0), "slide", pos=self.cur.pos + offset)
        yield from self._go(self._dur(0.5, 1.0), "slide", pos=self.cur.pos - 0.7 * offset)
        yield from self.release()
        yield from self.retreat()

    def poke(self) -> Iterator[FrameState]:
        """Press one pad against the side of the object on the table."""
        yaw = float(self.obj.yaw + self.rng.normal(0, 0.15))
        w = min(self.w_max, 2 * self.a + 0.025)
        side = self.rng.choice([-1.0, 1.0])  # which pad pokes
        gap = self.rng.uniform(0.003, 0.006)
        r_x = side * (w / 2 - self.a - gap)
        rot = tcp_rotation(yaw, 0.0)
        start = self.obj_pos - rot @ np.array(
            [r_x, self.rng.uniform(-0.004, 0.004), self.rng.uniform(-0.005, 0.005)]
        )
        yield from self._go(
            self._dur(0.3, 0.5),
            "poke",
            pos=start + np.array([0, 0, 0.05]),
            yaw=yaw,
            tilt=0.0,
            width=w,
        )
        yield from self._go(self._dur(0.3, 0.5), "poke", pos=start)
        press = start - side * rot[:, 0] * (gap + self.rng.uniform(0.0006, 0.0015))
        yield from self._go(self._dur(0.3, 0.5), "poke", pos=press)
        yield from self._hold(self._dur(0.1, 0.3), "poke")
        yield from self._go(self._dur(0.2, 0.4), "poke", pos=start)
        yield from self.retreat()

    def wander(self) -> Iterator[FrameState]:
        """Free-space motion away from the object (task mode's reaching and transport)."""
        far = self.obj_pos + np.array(
            [
                self.rng.uniform(-0.25, 0.25),
                self.rng.uniform(-0.25, 0.25),
                self.rng.uniform(0.1, 0.25),
            ]
        )
        yield from self._go(
            self._dur(1.0, 2.0),
            "wander",
            pos=far,
            yaw=self.cur.yaw + self.rng.normal(0, 0.4),
            tilt=self.rng.normal(0, 0.15),
            width=self.rng.uniform(0.05, self.w_max),
        )

    # ------------------------------------------------------------------ scripts
    def run(self) -> Iterator[FrameState]:
        """All frames of one episode."""
        if self.mode == "task":
            yield from self._task()
        else:
            yield from self._play()

    def _elapsed(self) -> float:
        return self.frames / self.fps

    def _play(self) -> Iterator[FrameState]:
        held_moves = [self.lift, self.drag, self.twist, self.squeeze]
        while self._elapsed() < self.duration:
            choice = self.rng.random()
            if choice < 0.08:
                yield from self.poke()
                continue
            if choice < 0.2:
                yield from self.slide()
                continue
            yield from self.approach()
            yield from self.grasp()
            for _ in range(int(self.rng.integers(4, 9))):
                if self._elapsed() >= self.duration:
                    break
                yield from held_moves[int(self.rng.integers(len(held_moves)))]()
            yield from self.release()
            yield from self.retreat()

    def _task(self) -> Iterator[FrameState]:
        yield from self.wander()
        while self._elapsed() < 0.45 * self.duration:
            yield from self.wander()
        yield from self.approach()
        yield from self._go(
            self._dur(0.2, 0.3), "grasp", width=self._squeeze_width(self.rng.uniform(0.5, 1.2))
        )
        self.allow_attach = True
        yield from self._go(self._dur(0.2, 0.3), "lift", pos=self.cur.pos + np.array([0, 0, 0.02]))
        yield from self._go(self._dur(0.2, 0.3), "place", pos=self.cur.pos - np.array([0, 0, 0.02]))
        yield from self.release()
        yield from self.retreat()
        while self._elapsed() < self.duration:
            yield from self.wander()

    # ------------------------------------------------------------------ physics
    def feedback(self, left: ContactState, right: ContactState) -> None:
        """Slip reported by the gel model for the frame just yielded moves the object."""
        self._last_states = (left, right)

    def _step(self, t: _Target, name: str) -> FrameState:
        dt = 1.0 / self.fps
        rot = tcp_rotation(t.yaw, t.tilt)
        obj, w = self.obj, t.width
        # slip from the previous frame: the object creeps along the load in the grip
        if self.held and self._last_states is not None:
            ls, rs = self._last_states
            if ls.slip or rs.slip:
                load = np.array(ls.tangential_n) + np.array(rs.tangential_n) * np.array([-1.0, 1.0])
                n = np.linalg.norm(load)
                if n > 1e-9:
                    du, dv = load / n * SLIP_SPEED * dt  # pad (u, v) = TCP (z, y) on the left pad
                    # it creeps until it meets the end of the pad (the finger's frame)
                    self.r_rel[2] = np.clip(self.r_rel[2] + du, -PAD_HALF[0], PAD_HALF[0])
                    self.r_rel[1] = np.clip(self.r_rel[1] + dv, -PAD_HALF[1], PAD_HALF[1])
                # torsional slip: the object turns less than the gripper does
                self.rel_angle -= 0.5 * (t.tilt - self._prev_tilt)
        if self.held:
            self.obj_pos = t.pos + rot @ self.r_rel
            self.obj_rot = rot @ self.rot_rel
            if self.obj_pos[2] < obj.rest_height:  # the table stops it: it slides up in the grip
                self.obj_pos[2] = obj.rest_height
                self.r_rel = rot.T @ (self.obj_pos - t.pos)
        r = rot.T @ (self.obj_pos - t.pos)
        d_l = obj.half_width - w / 2 - r[0]
        d_r = obj.half_width - w / 2 + r[0]
        if not self.held:
            if d_l > 0 and d_r > 0:  # closing on it centres the object
                r[0] = 0.0
            else:  # a single pad pushes it once the press exceeds what table friction holds
                push = 0.0003 + 0.001 * obj.mass  # m: light objects slide sooner
                if d_l > push and self._on_pads(r):
                    r[0] += d_l - push
                elif d_r > push and self._on_pads(r):
                    r[0] -= d_r - push
            self.obj_pos = t.pos + rot @ r
            self.obj_pos[2] = obj.rest_height
            r = rot.T @ (self.obj_pos - t.pos)
            d_l = obj.half_width - w / 2 - r[0]
            d_r = obj.half_width - w / 2 + r[0]
        if not self._on_pads(r):  # beside the fingers, not between the pads
            d_l = d_r = -1.0
        if not self.held and self.allow_attach and d_l > 1e-4 and d_r > 1e-4:
            self.held = True
            self.r_rel = r.copy()
            self.rot_rel = rot.T @ self.obj_rot
        elif self.held and d_l <= 0 and d_r <= 0:  # let go: it drops to the table
            self.held = False
            self.obj_pos = self.obj_pos.copy()
            self.obj_pos[2] = obj.rest_height
        # loads the object puts on the pads (TCP frame), from its motion in the world / grip
        obj_in_tcp = rot.T @ (self.obj_pos - t.pos)
        load = np.zeros(3)
        torque_x = 0.0
        if self.held:
            on_table = self.obj_pos[2] <= obj.rest_height + 1e-3
            if on_table:
                moved = self.obj_pos - self._prev_obj_world
                v = moved[:2] / dt
                if np.linalg.norm(v) > 1e-3:
                    f_world = np.zeros(3)
                    f_world[:2] = -obj.table_friction * obj.mass * GRAVITY * v / np.linalg.norm(v)
                    load = rot.T @ f_world
                tilt_rate = (t.tilt - self._prev_tilt) / dt
                if abs(tilt_rate) > 1e-3:
                    torque_x = (
                        -np.sign(tilt_rate)
                        * obj.table_friction
                        * obj.mass
                        * GRAVITY
                        * (2 / 3)
                        * obj.half_width
                        * 1e3
                    )
            else:
                load = rot.T @ np.array([0.0, 0.0, -obj.mass * GRAVITY])
        elif self._prev_obj_in_tcp is not None:
            rel_v = (obj_in_tcp - self._prev_obj_in_tcp) / dt
            if np.linalg.norm(rel_v[1:]) > 1e-3:  # rubbing: ask for more than friction holds
                load = 100.0 * rel_v / np.linalg.norm(rel_v[1:])
        self._prev_obj_in_tcp = obj_in_tcp
        self._prev_obj_world = self.obj_pos.copy()
        self._prev_tilt = t.tilt
        both = d_l > 0 and d_r > 0
        share = 0.5 if both else 1.0
        contacts = (
            self._contact(d_l, obj_in_tcp, +1, share * load, -share * torque_x),
            self._contact(d_r, obj_in_tcp, -1, share * load, share * torque_x),
        )
        self.frames += 1
        return FrameState(
            t.pos.copy(), rot, float(w), self.obj_pos.copy(), self.obj_rot.copy(), contacts, name
        )

    def _on_pads(self, r: np.ndarray) -> bool:
        """Whether the object (centre ``r`` in the TCP frame) overlaps the pads in their plane."""
        reach = float(np.max(self.obj.extent))
        return abs(r[2]) < PAD_HALF[0] + reach and abs(r[1]) < PAD_HALF[1] + reach

    def _contact(
        self, depth_m: float, r: np.ndarray, side: int, load: np.ndarray, torque: float
    ) -> Contact | None:
        return pad_contact(self.obj, depth_m, r, side, load, torque, self.rel_angle)
