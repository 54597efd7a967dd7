"""``peg_in_hole``: insert a held peg whose offset in the grasp only the pads can see.

A plate (the catalogue's ``plate``: 12 x 12 x 3 cm, fixed on the table) has a round hole 25 mm
deep with 1.5 mm of radial play around the 5 mm peg, its top widened by a 3 mm 45 degree
chamfer. The peg (``cylinder``, 5 cm long) is held upright between the pads, its tip 2-4 cm
above the plate, the TCP over the hole's axis within :data:`START_JITTER` (the wrist camera
cannot line up a 3 mm chamfer at 64 px, so the start does it). The hidden condition is the
peg's offset in the grasp, along the pads' v (the TCP's y), uniform in +-8 mm: the pads'
imprint sits there, while the wrist camera sees the same image for every offset, because the
held peg is not drawn (``ObjectSpec.visible=False``: on the gripper the fingers hide it) and
nothing else depends on the offset (the TCP pose and the commanded width are the same, and the
peg hangs on the pads' contact line, so it puts no torque on them). A peg the pads have let go
of is drawn.

Nothing is scripted about the insertion: a tip that comes down with the peg's axis within
chamfer + play (4.5 mm; the octagonal hole's corners 8 % more) of the hole's lands on the
chamfer's slope, and the slope's push (the peg's and plate's friction 0.2) slides the peg
across the gels (the pads' friction 0.9 x the grip) until it drops into the hole; a tip that
comes down on the plate's top stops there and is pushed up the pads as the hand keeps
descending (``pushed``; the pads slip). Success: the tip 15 mm below the plate's top inside the
hole. Failure: the peg leaves the pads before its tip is in the hole (``dropped``), or the time
limit.

The start: the peg would fall during the reset's grasp (it closes over 0.3 s), so gravity is off
until both pads hold it (a hand holding the peg in place while the fingers close).

The expert knows the offset (the peg's actual place, from MuJoCo) and aims the peg's tip, not
the TCP, at the hole; ``blind=True`` aims the TCP (offset assumed 0) and gets in only when the
offset is within the chamfer and play: about 56 % of the +-8 mm draws.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from exumi_jax.sim.physics.scene import HIDDEN_GROUP, ObjectSpec
from exumi_jax.sim.scene import SceneObject, tcp_rotation
from exumi_jax.sim.tasks.base import encode_action
from exumi_jax.sim.tasks.physics_env import PhysicsTaskEnv

if TYPE_CHECKING:
    import mujoco

__all__ = ["PegInHole", "PegInHoleExpert"]

PLATE = (0.06, 0.015)  # m, half side and half thickness
PLATE_TOP = 2 * PLATE[1]
PEG_R, PEG_LEN = 0.005, 0.05  # m
CLEARANCE = 0.0015  # m, radial play of the peg in the hole
CHAMFER = 0.003  # m, the 45 degree entry
HOLE_DEPTH = 0.025  # m
INSERTED = 0.015  # m, success depth of the tip below the plate's top
MAX_OFFSET = 0.008  # m, hidden offset of the peg along the pads
DEPTH_IN_GRIP = 0.01  # m, the peg's centre below the TCP along the approach
GRIP_MM = 0.8  # commanded squeeze per side
START_CLEARANCE = 0.001  # m per side, the start's opening around the peg
START_JITTER = 0.001  # m, the start's lateral distance from the hole's axis, at most
SPEED, DESCENT = 0.05, 0.03  # m/s, the expert's lateral moves and its descent
HOVER = 0.008  # m, the expert lines up with the tip this far above the plate
FINAL = 0.018  # m, the expert's descent stops with the (nominal) tip this deep
AIMED = 0.0005  # m, the expert's lateral tolerance before it descends
PUSHED = 0.001  # m, the peg moved up the pads this far: pushed
PEG, HOLE = "peg", "plate"
GRAVITY = (0.0, 0.0, -9.81)


class PegInHole(PhysicsTaskEnv):
    name = "peg_in_hole"
    default_max_steps = 60
    conditions = {"offset_minus": {"offset": -0.005}, "offset_plus": {"offset": 0.005}}
    manipulated = PEG

    # one compiled scene for every episode; _configure places them and sets the colours
    objects = (
        ObjectSpec(
            "plate", (*PLATE, PEG_R + CLEARANCE, HOLE_DEPTH), chamfer=CHAMFER, friction=0.2,
            name=HOLE,
        ),
        ObjectSpec(
            "cylinder", (PEG_R, PEG_LEN / 2), z=0.1, mass=0.02, friction=0.2, visible=False,
            name=PEG,
        ),
    )  # fmt: skip

    def _reset(self, hidden: dict[str, Any]) -> None:
        rng = self.rng
        offset = hidden.pop("offset", None)
        if hidden:
            raise ValueError(f"peg_in_hole: the hidden condition is offset=METRES, got {hidden}")
        draw = float(rng.uniform(-MAX_OFFSET, MAX_OFFSET))
        self.offset_drawn = draw if offset is None else float(offset)
        peg_rgb = tuple(int(c) for c in rng.integers(40, 220, 3))
        grey = int(rng.integers(120, 200))
        self.peg = SceneObject("cylinder", np.array([PEG_R, PEG_R, PEG_LEN / 2]), peg_rgb)
        self.plate = SceneObject(
            "box_edge", np.array([PLATE[0], PLATE[0], PLATE[1]]), (grey, grey, grey - 20)
        )
        hole_r = PEG_R + CLEARANCE
        self.hole_mark = SceneObject("box_edge", np.array([hole_r, hole_r, 0.0005]), (20, 20, 25))
        self.hole = np.array([rng.uniform(-0.04, 0.04), rng.uniform(-0.04, 0.04), PLATE_TOP])
        self.tcp_rot = tcp_rotation(float(rng.uniform(-0.3, 0.3)), 0.0)
        jitter = rng.uniform(-START_JITTER, START_JITTER, 2) / np.sqrt(2)
        tip_above = float(rng.uniform(0.02, 0.04))
        self.tcp_pos = self.hole + np.array([*jitter, tip_above + PEG_LEN / 2 + DEPTH_IN_GRIP])
        self.width = 2 * (PEG_R - GRIP_MM * 1e-3)
        self.start_width = 2 * (PEG_R + START_CLEARANCE)
        self.held, self.dropped, self.pushed, self.was_in_hole = True, False, False, False
        self.aim_error: float | None = None

    def _configure(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        model.body_pos[model.body(HOLE).id] = self.hole * [1, 1, 0]
        grey = np.array(self.plate.colour) / 255.0
        for g in self.world.spec.geoms[0]:
            model.geom_rgba[model.geom(g).id, :3] = grey
        model.geom_rgba[model.geom(PEG).id, :3] = np.array(self.peg.colour) / 255.0
        adr = model.joint(model.body(PEG).jntadr[0]).qposadr[0]
        in_tcp = np.array([0.0, self.offset_drawn, DEPTH_IN_GRIP])
        data.qpos[adr : adr + 3] = self.tcp_pos + self.tcp_rot @ in_tcp
        data.qpos[adr + 3 : adr + 7] = (1.0, 0.0, 0.0, 0.0)  # upright: its axis along the approach
        model.geom_group[model.geom(PEG).id] = HIDDEN_GROUP  # held: hidden by the fingers
        model.opt.gravity[:] = 0.0  # until the pads hold it (see the module's docstring)

    # ------------------------------------------------------------------ state from the world
    def peg_in_tcp(self) -> np.ndarray:
        """The peg's centre in the gripper's actual TCP frame ``(3,)``, m."""
        pos, rot = self.world.tcp_pose()
        return rot.T @ (self.world.object_pose(PEG)[0] - pos)

    def tip(self) -> np.ndarray:
        """The peg's lower end ``(3,)``, world, m."""
        pos, rot = self.world.object_pose(PEG)
        axis = rot[:, 2] if rot[2, 2] > 0 else -rot[:, 2]  # pointing up
        return pos - axis * PEG_LEN / 2

    @property
    def offset(self) -> float:
        """The peg's offset along the pads' v (the TCP's y), m: the hidden condition."""
        return float(self.peg_in_tcp()[1])

    def in_hole(self) -> bool:
        """Whether the tip is in the bore (past the chamfer): there the hole holds it upright."""
        tip = self.tip()
        lateral = float(np.linalg.norm(tip[:2] - self.hole[:2]))
        return bool(tip[2] < PLATE_TOP - CHAMFER and lateral < PEG_R + CLEARANCE)

    def inserted_depth(self) -> float:
        """The tip's depth below the plate's top over the hole (within the chamfer's top), m;
        0 elsewhere."""
        tip = self.tip()
        over = np.linalg.norm(tip[:2] - self.hole[:2]) < PEG_R + CLEARANCE + CHAMFER
        return float(max(PLATE_TOP - tip[2], 0.0)) if over else 0.0

    def _sense(self, reset: bool = False) -> None:
        grips = all(self.touching(PEG))
        if grips:  # held: let it hang on the pads
            self.world.model.opt.gravity[:] = GRAVITY
        if reset:
            self.grip_depth = float(self.peg_in_tcp()[2])
        elif self.held:
            up = self.grip_depth - float(self.peg_in_tcp()[2])
            self.pushed = self.pushed or up > PUSHED
        tip = self.tip()
        if self.aim_error is None and tip[2] < PLATE_TOP:
            self.aim_error = float(np.linalg.norm(tip[:2] - self.hole[:2]))
        # let go before the tip was in the hole (at the start of the step that lost it): it
        # falls, whether or not it happens to fall into the hole
        if self.held and not grips and not (self.was_in_hole or reset):
            self.dropped = True
        if grips and not self.held:  # a grasp that closes after the reset (settle_steps = 0)
            self.grip_depth = float(self.peg_in_tcp()[2])
        if self.held and not grips:  # let go: the camera draws it (the fingers hid it)
            self.world.model.geom_group[self.world.model.geom(PEG).id] = 0
        self.held = grips
        self.was_in_hole = self.in_hole()

    def _status(self) -> tuple[bool, str] | None:
        if self.dropped:
            return False, "dropped the peg outside the hole"
        depth = self.inserted_depth()
        if depth >= INSERTED:
            return True, f"inserted {depth * 1e3:.0f} mm"
        return None

    def _scene(self):
        mark = self.hole + np.array([0.0, 0.0, 0.0005])
        plate = self.hole * [1, 1, 0] + np.array([0.0, 0.0, PLATE[1]])
        extras = ((self.plate, plate, np.eye(3)), (self.hole_mark, mark, np.eye(3)))
        # a held peg is hidden by the fingers; a released one is drawn
        pos, rot = self.world.object_pose(PEG)
        return self.peg, pos, rot, extras, not self.held

    def privileged(self) -> dict[str, Any]:
        """``offset_m`` is the peg's offset now (the chamfer slides it along the pads). Also
        ``aim_error_m``: the tip's lateral distance from the hole's axis when it first
        came down to the plate's top (None before): within chamfer and play it goes in."""
        return {"offset_m": self.offset, "inserted_m": self.inserted_depth(), "pushed": self.pushed,
                "aim_error_m": self.aim_error}  # fmt: skip


class PegInHoleExpert:
    """Aims the peg's tip (privileged: MuJoCo's peg) over the hole, then descends to the final
    depth. ``blind=True`` aims the TCP as if the peg were centred on the pads."""

    reads_observations = False  # privileged state only

    def __init__(self, env: PegInHole, blind: bool = False):
        self.env, self.blind = env, blind
        self.descending = False

    def reset(self, seed: int | None = None) -> None:
        self.descending = False

    def __call__(self, obs: dict[str, np.ndarray] | None) -> np.ndarray:
        env = self.env
        step = 1.0 / env.cfg.control_hz
        pos = env.tcp_pos.copy()
        nominal = env.tcp_rot @ np.array([0.0, 0.0, DEPTH_IN_GRIP + PEG_LEN / 2])  # TCP -> tip
        if self.blind:
            tip = pos + nominal
        else:  # where the tip is, relative to the commanded TCP (the wrist trails it a little)
            tip = pos + (env.tip() - env.world.tcp_pose()[0])
        err = env.hole[:2] - tip[:2]
        dist = float(np.linalg.norm(err))
        pos[:2] += err * min(1.0, SPEED * step / max(dist, 1e-9))
        if not self.descending:  # line up at the hover height first
            hover = PLATE_TOP + HOVER - tip[2]
            pos[2] += np.clip(hover, -SPEED * step, SPEED * step)
            self.descending = dist <= AIMED and abs(hover) < 1e-4
        else:  # down until the nominal tip is FINAL deep
            floor = PLATE_TOP - FINAL - nominal[2]
            pos[2] = max(pos[2] - DESCENT * step, floor)
        return encode_action(pos, env.tcp_rot, env.width)[None]
