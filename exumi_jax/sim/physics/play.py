"""Scripted play on the MuJoCo world: one object, motion primitives, the frames they make.

An episode is one object of :data:`PLAY_KINDS` on the table (free objects drawn from the
catalogue's sizes, masses and frictions; a drawer behind a knob with a resistance; a bottle
whose cap turns against a friction) and a scripted session with it. Each primitive (approach,
grasp, lift, shake, drag, tilt, squeeze, pull, turn, slide, poke, release, wander) is planned
from the *simulated* state (where MuJoCo put the object after the last push, pull or slip),
turned into minimum-jerk TCP and width targets, and stepped one camera frame at a time with
:meth:`~exumi_jax.sim.physics.world.World.step`. Nothing about contact or slip is scripted:
closing the fingers on an object starts MuJoCo contacts, opening them ends them, and a pull, a
turn or a weight beyond what the grip's friction holds slides the object over the gels.

What makes the play data cover the tasks' contacts (``pull_drawer``, ``peg_in_hole``,
``put_ball``, ``open_bottle``): upright thin cylinders and knobs held along the pads' u, drawers
pulled against resistances on both sides of the grip's hold, caps turned against frictions on
both sides of it, soft and firm balls, and light grips whose holds the weights, the shakes and
the pads' slides along fixed objects exceed.

Grip numbers (MuJoCo's pads, :mod:`~exumi_jax.sim.physics.scene`): about half of a commanded
per-side squeeze goes into the gel, 5 N per mm on each pad's contact points, so a grip holds
about ``0.9 x 2 x 5 N/mm x squeeze / 2``: 4-9 N at the light grips (0.5-1 mm), 14-18 N at the
normal ones (1.5-2 mm), 27-40 N at the firm ones (3-4.5 mm).

``mode="task"``: mostly free-space motion (reaching and transport) and one short grasp; fewer
than a tenth of the frames touch.

Determinism: every choice draws from the ``rng`` given; the world is deterministic for the
same reset and targets, so the same rng state gives the same frames.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from exumi_jax.sim.physics.objects import ObjectSpec
from exumi_jax.sim.physics.scene import W_MAX
from exumi_jax.sim.physics.world import World
from exumi_jax.sim.scene import PAD_HALF, tcp_rotation

__all__ = ["PLAY_KINDS", "PlayScript", "PlayFrame", "sample_play_object", "OBJECT_NAME"]

PLAY_KINDS = ("box", "cylinder", "cylinder_lying", "sphere", "knob", "cap")
OBJECT_NAME = "obj"  # the body (and main geom) of the episode's object
PAD_CLEARANCE = 0.0025  # m, the pads' lower edge above the table at the lowest grasp
MIN_GRASP_Z = PAD_HALF[0] + PAD_CLEARANCE  # m, the lowest TCP of a top-down grasp
GRIPS_MM = {"light": (0.5, 1.0), "normal": (1.5, 2.0), "firm": (3.0, 4.5)}  # per side


@dataclass
class PlayFrame:
    """One frame's commanded targets and the primitive that made it (the state is the world's)."""

    tcp_pos: np.ndarray  # (3,) m, the commanded TCP
    tcp_rot: np.ndarray  # (3, 3)
    width: float  # m, the commanded opening
    primitive: str


def _rgba(rng: np.random.Generator) -> tuple[float, float, float, float]:
    r, g, b = (int(c) / 255.0 for c in rng.integers(40, 220, size=3))
    return (r, g, b, 1.0)


def sample_play_object(rng: np.random.Generator, kind: str) -> ObjectSpec:
    """One play object of ``kind`` (one of :data:`PLAY_KINDS`), named :data:`OBJECT_NAME`, near
    the table's centre. Sizes in m, masses in kg, a drawer's resistance in N, a cap's in N m."""
    if kind not in PLAY_KINDS:
        raise ValueError(f"unknown play object kind {kind!r}; expected one of {PLAY_KINDS}")
    u = rng.uniform
    xy = (float(u(-0.08, 0.08)), float(u(-0.08, 0.08)))
    common = dict(xy=xy, yaw=float(u(-np.pi, np.pi)), rgba=_rgba(rng), name=OBJECT_NAME)
    free = dict(mass=float(u(0.05, 0.5)), friction=float(u(0.3, 0.9)))
    if kind == "box":
        size = (float(u(0.012, 0.03)), float(u(0.012, 0.03)), float(u(0.012, 0.035)))
        return ObjectSpec("box", size, **common, **free)
    if kind == "cylinder":  # upright, thin ones like a peg or a knob
        return ObjectSpec(
            "cylinder", (float(u(0.005, 0.02)), float(u(0.02, 0.05))), **common, **free
        )
    if kind == "cylinder_lying":
        return ObjectSpec(
            "cylinder_lying", (float(u(0.01, 0.02)), float(u(0.03, 0.06))), **common, **free
        )
    if kind == "sphere":  # a firm or a soft ball, some slippery
        soft = rng.random() < 0.5
        return ObjectSpec(
            "sphere", (float(u(0.014, 0.03)),), **common, **free,
            compliance=float(u(0.3, 0.6)) if soft else 0.0, pad_friction=float(u(0.4, 0.9)),
        )  # fmt: skip
    if kind == "knob":  # a drawer: resistance from well below to well above a normal grip's hold
        return ObjectSpec(
            "knob", (float(u(0.005, 0.009)), 0.015), **common, mass=0.3,
            joint_friction=float(np.exp(u(np.log(1.0), np.log(35.0)))),
            joint_damping=float(u(10.0, 150.0)), travel=0.12,
        )  # fmt: skip
    return ObjectSpec(  # a cap: friction from a loose to a tight cap
        "cap", (float(u(0.012, 0.017)), 0.009), **common, mass=0.2,
        joint_friction=float(np.exp(u(np.log(0.02), np.log(0.5)))),
        joint_damping=float(u(0.005, 0.01)),
    )  # fmt: skip


def _minjerk(s: float) -> float:
    return 10 * s**3 - 15 * s**4 + 6 * s**5


class PlayScript:
    """Runs a play (``mode="play"``) or mostly free-space (``mode="task"``) script on ``world``.

    :meth:`run` resets ``world`` with ``obj`` and yields a :class:`PlayFrame` after each camera
    frame's :meth:`World.step`; the caller reads the world's state (pads, camera, pose) then.

    Args:
      world: the MuJoCo world (reset here).
      obj: the object (:func:`sample_play_object`).
      rng: drives every choice.
      fps: frame rate, Hz (one ``World.step`` of ``1 / fps`` per frame).
      duration: target length, s (the last primitive finishes, then the gripper opens).
      mode: ``"play"`` or ``"task"``.
      seed: the world's seed (its noise generator; the physics does not use it).
    """

    def __init__(
        self,
        world: World,
        obj: ObjectSpec,
        rng: np.random.Generator,
        fps: float = 30.0,
        duration: float = 8.0,
        mode: str = "play",
        seed: int = 0,
    ):
        if mode not in ("play", "task"):
            raise ValueError(f"mode must be 'play' or 'task', got {mode!r}")
        if obj.name != OBJECT_NAME:
            raise ValueError(f"the play object is named {OBJECT_NAME!r}, got {obj.name!r}")
        self.world, self.obj, self.rng = world, obj, rng
        self.fps, self.duration, self.mode, self.seed = fps, duration, mode, seed
        self.frames = 0

    # ------------------------------------------------------------------ state
    @property
    def a(self) -> float:
        """Half the object's width between the pads, m."""
        o = self.obj
        return o.size[0] if o.kind != "box" else min(o.size[0], o.size[1])

    def _target(self) -> np.ndarray:
        """The point the pads close on (world, m), where MuJoCo has the object now."""
        d = self.world.data
        return d.geom(OBJECT_NAME).xpos.copy()

    def _object_yaw(self) -> float:
        """A yaw that closes the fingers across the object (a box across its narrow side, a
        lying cylinder across its axis; anything for a round object seen from above)."""
        rot = self.world.data.geom(OBJECT_NAME).xmat.reshape(3, 3)
        o = self.obj
        if o.kind == "box":  # the closing axis along the box's shorter horizontal side
            axis = rot[:, 0] if o.size[0] <= o.size[1] else rot[:, 1]
        elif o.kind == "cylinder_lying":  # across the axis (the geom's z)
            axis = np.array([-rot[1, 2], rot[0, 2], 0.0])
        else:
            return float(self.rng.uniform(-np.pi, np.pi))
        return float(np.arctan2(axis[1], axis[0]) + self.rng.normal(0.0, 0.08))

    def _elapsed(self) -> float:
        return self.frames / self.fps

    # ------------------------------------------------------------------ motion
    def _go(self, dur: float, name: str, pos=None, yaw=None, tilt=None, width=None):
        """Minimum-jerk from the current targets to the given ones over ``dur`` s."""
        a_pos, a_yaw, a_tilt, a_w = self.pos, self.yaw, self.tilt, self.width
        b_pos = a_pos if pos is None else np.asarray(pos, np.float64)
        b_yaw = a_yaw if yaw is None else float(yaw)
        b_tilt = a_tilt if tilt is None else float(tilt)
        b_w = a_w if width is None else float(np.clip(width, 0.0, W_MAX))
        n = max(int(round(dur * self.fps)), 1)
        for k in range(1, n + 1):
            s = _minjerk(k / n)
            self.pos = a_pos + s * (b_pos - a_pos)
            self.yaw = a_yaw + s * (b_yaw - a_yaw)
            self.tilt = a_tilt + s * (b_tilt - a_tilt)
            self.width = a_w + s * (b_w - a_w)
            rot = tcp_rotation(self.yaw, self.tilt)
            self.world.step(self.pos, rot, self.width, 1.0 / self.fps)
            self.frames += 1
            yield PlayFrame(self.pos.copy(), rot, self.width, name)
        self.pos, self.yaw, self.tilt, self.width = b_pos, b_yaw, b_tilt, b_w

    def _dur(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))

    def _open_width(self) -> float:
        return min(W_MAX, 2 * self.a + self.rng.uniform(0.008, 0.02))

    def _grip_width(self, grip: str) -> float:
        return 2 * self.a - 2e-3 * self.rng.uniform(*GRIPS_MM[grip])

    def _grasp_height(self, centre: np.ndarray) -> float:
        """The TCP's height for a top-down grasp at ``centre``: the object's centre, anywhere
        along a tall one's side, never so low that the pads touch the table."""
        o = self.obj
        if o.kind in ("box", "cylinder"):
            half = o.size[-1]
            z = centre[2] + self.rng.uniform(-0.5, 0.6) * max(half - PAD_HALF[0] * 0.5, 0.0)
        else:
            z = centre[2] + self.rng.uniform(-0.002, 0.003)
        return max(z, MIN_GRASP_Z)

    # ------------------------------------------------------------------ primitives
    def settle(self) -> Iterator[PlayFrame]:
        """Hold still until the object rests (a pushed ball rolls on), at most 1.5 s."""
        for _ in range(int(1.5 * self.fps)):
            if self.obj.kind in ("knob", "cap"):
                return
            v, w = self.world.object_velocity(OBJECT_NAME)
            if np.linalg.norm(v) < 0.005 and np.linalg.norm(w) < 0.3:
                return
            yield from self._go(1.0 / self.fps, "wait")

    def approach(self) -> Iterator[PlayFrame]:
        yield from self.settle()
        centre = self._target()
        yaw = self._object_yaw()
        # the yaw nearest the current one (a top-down grasp is the same turned by pi)
        yaw += np.pi * np.round((self.yaw - yaw) / np.pi)
        # off the centre along the pads' v (not on a cap: the turn is about its axis)
        v = 0.0 if self.obj.kind == "cap" else self.rng.uniform(-0.004, 0.004)
        off = tcp_rotation(yaw, 0.0) @ np.array([0.0, v, 0.0])
        grasp = np.array([centre[0], centre[1], self._grasp_height(centre)]) - off
        above = grasp + np.array([0.0, 0.0, self.rng.uniform(0.03, 0.06)])
        w = self._open_width()
        yield from self._go(self._dur(0.25, 0.4), "approach", pos=above, yaw=yaw, tilt=0.0, width=w)
        # the descent aims at where the object is now (it may have rolled on)
        grasp[:2] += (self._target() - centre)[:2]
        yield from self._go(self._dur(0.2, 0.35), "approach", pos=grasp)

    def grasp(self, grip: str) -> Iterator[PlayFrame]:
        yield from self._go(self._dur(0.25, 0.5), "grasp", width=self._grip_width(grip))
        yield from self._go(self._dur(0.1, 0.3), "hold")

    def release(self) -> Iterator[PlayFrame]:
        yield from self._go(self._dur(0.2, 0.35), "release", width=self._open_width())
        yield from self._go(self._dur(0.15, 0.3), "retreat", pos=self.pos + [0.0, 0.0, 0.03])

    def lift(self) -> Iterator[PlayFrame]:
        down = self.pos.copy()
        yield from self._go(self._dur(0.5, 0.9), "lift", pos=down + [0, 0, self._dur(0.03, 0.08)])
        if self.rng.random() < 0.5:
            yield from self.shake()
        yield from self._go(self._dur(0.2, 0.5), "hold")
        yield from self._go(self._dur(0.5, 0.9), "place", pos=down)

    def shake(self) -> Iterator[PlayFrame]:
        """Fast up-down strokes while lifted: a few g on a light grip's hold."""
        amp = self._dur(0.008, 0.02)
        base = self.pos.copy()
        for _ in range(int(self.rng.integers(2, 5))):
            yield from self._go(self._dur(0.1, 0.16), "shake", pos=base + [0, 0, amp])
            yield from self._go(self._dur(0.1, 0.16), "shake", pos=base - [0, 0, amp])
        yield from self._go(0.15, "shake", pos=base)

    def drag(self) -> Iterator[PlayFrame]:
        ang = self.rng.uniform(-np.pi, np.pi)
        step = self._dur(0.03, 0.07) * np.array([np.cos(ang), np.sin(ang), 0.0])
        target = self.pos + step
        target[:2] = np.clip(target[:2], -0.15, 0.15)
        yield from self._go(self._dur(0.6, 1.2), "drag", pos=target)

    def tilt_turn(self) -> Iterator[PlayFrame]:
        """Tilt about the closing axis and back: the object's weight turns on the gels."""
        amount = self.rng.choice([-1.0, 1.0]) * self._dur(0.2, 0.5)
        yield from self._go(self._dur(0.4, 0.8), "tilt", tilt=amount)
        yield from self._go(self._dur(0.4, 0.8), "tilt", tilt=0.0)

    def squeeze(self) -> Iterator[PlayFrame]:
        grip = ("light", "normal", "firm")[int(self.rng.integers(3))]
        yield from self._go(self._dur(0.3, 0.6), "squeeze", width=self._grip_width(grip))
        yield from self._go(self._dur(0.1, 0.3), "hold")

    def pull(self) -> Iterator[PlayFrame]:
        """Open the drawer by its knob (along the drawer's -y), then perhaps push it back."""
        yaw = self.obj.yaw
        out = np.array([np.sin(yaw), -np.cos(yaw), 0.0])  # the drawer's -y in the world
        start = self.pos.copy()
        dist = self._dur(0.03, 0.08)
        yield from self._go(dist / self._dur(0.02, 0.08), "pull", pos=start + dist * out)
        if self.rng.random() < 0.5:
            yield from self._go(self._dur(0.6, 1.2), "push", pos=start + 0.2 * dist * out)

    def turn(self) -> Iterator[PlayFrame]:
        """Turn the cap about its axis (the TCP's approach) by up to a quarter turn, mostly
        opening; a tight cap slides round a light grip."""
        sign = 1.0 if self.rng.random() < 0.7 else -1.0
        angle = sign * self._dur(0.4, np.pi / 2)
        yield from self._go(abs(angle) / self._dur(1.5, 3.0), "turn", yaw=self.yaw + angle)

    def slide(self) -> Iterator[PlayFrame]:
        """Pinch a fixed object lightly and rub the pads along it (u: up-down, v: sideways)."""
        rot = tcp_rotation(self.yaw, self.tilt)
        axis = rot[:, 2] if self.rng.random() < 0.5 else rot[:, 1]
        amount = self.rng.choice([-1.0, 1.0]) * self._dur(0.004, 0.009)
        yield from self._go(self._dur(0.4, 0.8), "slide", pos=self.pos + amount * axis)
        yield from self._go(self._dur(0.4, 0.8), "slide", pos=self.pos - 1.5 * amount * axis)

    def poke(self) -> Iterator[PlayFrame]:
        """Press one pad against the object's side."""
        centre = self._target()
        yaw = self._object_yaw()
        w = min(W_MAX, 2 * self.a + 0.025)
        side = self.rng.choice([-1.0, 1.0])
        gap = self._dur(0.003, 0.006)
        rot = tcp_rotation(yaw, 0.0)
        start = np.array([centre[0], centre[1], self._grasp_height(centre)])
        start -= rot @ np.array([side * (w / 2 - self.a - gap), 0.0, 0.0])
        yield from self._go(self._dur(0.3, 0.5), "poke", pos=start + [0, 0, 0.04], yaw=yaw,
                            tilt=0.0, width=w)  # fmt: skip
        yield from self._go(self._dur(0.3, 0.5), "poke", pos=start)
        press = start - side * rot[:, 0] * (gap + self._dur(0.0008, 0.002))
        yield from self._go(self._dur(0.3, 0.5), "poke", pos=press)
        yield from self._go(self._dur(0.1, 0.3), "poke")
        yield from self._go(self._dur(0.2, 0.4), "poke", pos=start)
        yield from self._go(self._dur(0.2, 0.4), "retreat", pos=start + [0, 0, 0.04])

    def wander(self) -> Iterator[PlayFrame]:
        """Free-space motion away from the object (task mode's reaching and transport)."""
        far = self._target() + np.array(
            [self.rng.uniform(-0.2, 0.2), self.rng.uniform(-0.2, 0.2), self.rng.uniform(0.1, 0.2)]
        )
        yield from self._go(
            self._dur(1.0, 2.0), "wander", pos=far, yaw=self.yaw + self.rng.normal(0, 0.4),
            tilt=float(self.rng.normal(0, 0.15)), width=self.rng.uniform(0.05, W_MAX),
        )  # fmt: skip

    # ------------------------------------------------------------------ scripts
    def start(self) -> None:
        """Reset the world with the object, the gripper open 20 cm above the table near it."""
        centre = np.array([*self.obj.xy, 0.0])
        self.pos = centre + np.array([*self.rng.uniform(-0.06, 0.06, size=2), 0.2])
        self.yaw, self.tilt, self.width = float(self.rng.uniform(-np.pi, np.pi)), 0.0, W_MAX
        self.world.reset(self.seed, [self.obj], self.pos, tcp_rotation(self.yaw, 0.0), W_MAX)
        self.frames = 0

    def run(self) -> Iterator[PlayFrame]:
        """:meth:`start`, then yield every frame of the episode."""
        self.start()
        yield from self._task() if self.mode == "task" else self._play()

    def _held_moves(self):
        kind = self.obj.kind
        if kind == "knob":
            return [self.pull, self.slide, self.squeeze]
        if kind == "cap":
            return [self.turn, self.turn, self.slide, self.squeeze]
        return [self.lift, self.lift, self.drag, self.tilt_turn, self.squeeze]

    def _play(self) -> Iterator[PlayFrame]:
        moves = self._held_moves()
        while self._elapsed() < self.duration:
            if self.obj.kind not in ("knob", "cap") and self.rng.random() < 0.06:
                yield from self.poke()
                continue
            yield from self.approach()
            grip = ("light", "normal", "normal", "firm")[int(self.rng.integers(4))]
            yield from self.grasp(grip)
            for _ in range(int(self.rng.integers(3, 8))):
                if self._elapsed() >= self.duration:
                    break
                yield from moves[int(self.rng.integers(len(moves)))]()
            yield from self.release()

    def _task(self) -> Iterator[PlayFrame]:
        while self._elapsed() < 0.45 * self.duration:
            yield from self.wander()
        yield from self.approach()
        yield from self.grasp("normal")
        yield from self._go(self._dur(0.2, 0.3), "hold")
        yield from self.release()
        while self._elapsed() < self.duration:
            yield from self.wander()
