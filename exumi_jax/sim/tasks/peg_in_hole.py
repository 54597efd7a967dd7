"""``peg_in_hole``: insert a held peg whose offset in the grasp only the pads can see.

Scene: a plate (a block with its top at ``PLATE_TOP``) with a round hole, and a peg held upright
between the pads, 2-4 cm above the hole: the TCP starts over the hole's axis (within
``START_JITTER``), as after a coarse approach. The peg sits off-centre on the pads by a hidden
offset along the pad (TCP y, the pads' v axis) of up to +-8 mm; the wrist camera does not draw
the held peg (on the gripper the fingers hide it), so the camera sees the same image for every
offset, while the peg's imprint on the pads moves with it. The start is lined up because the
wrist camera cannot do that part at the policies' resolution: at 64 px it sees the plate at
~0.13 px/mm, so the 3 mm chamfer is under half a pixel (with starts up to 3 cm off, the first
policy table's vision-only and direct-touch policies met the plate a median 24 / 17 mm off the
axis and never inserted, while the task's point, the grasp offset, went untested).

Physics: the peg moves rigidly with the grip. Its tip enters the hole only when it is within the
chamfer (3 mm) of the hole's axis; otherwise the plate stops it and it is pushed up in the grip (the
pads slip along u: shear and slip on both pads). Inside the hole it is guided: a lateral error
pushes it along the pads instead. Opening the gripper releases it: inside the hole it stays,
elsewhere it falls over (failure). Success: the tip 15 mm below the plate's top.

The expert knows the offset and aims the peg, not the TCP, at the hole; ``blind=True`` aims the
TCP (offset assumed 0) and succeeds only when the offset is inside the chamfer.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from exumi_jax.sim.scene import PAD_HALF, SceneObject, pad_contact, tcp_rotation
from exumi_jax.sim.tasks.base import TaskEnv, encode_action

__all__ = ["PegInHole", "PegInHoleExpert"]

PLATE = np.array([0.06, 0.06, 0.015])  # half extents, m
PLATE_TOP = 2 * PLATE[2]
PEG_R, PEG_LEN = 0.005, 0.05  # m
CLEARANCE = 0.0015  # m, radial play of the peg in the hole
CHAMFER = 0.003  # m, the chamfered entry guides a tip this close to the axis into the hole
HOLE_DEPTH = 0.025  # m
INSERTED = 0.015  # m, success depth of the tip below the plate's top
MAX_OFFSET = 0.008  # m, hidden offset of the peg along the pads
GRIP_MM = 0.8
SPEED = 0.05  # m/s, the expert's moves
START_JITTER = 0.001  # m, the start's lateral distance from the hole's axis, at most


class PegInHole(TaskEnv):
    name = "peg_in_hole"
    default_max_steps = 60
    conditions = {"offset_minus": {"offset": -0.005}, "offset_plus": {"offset": 0.005}}

    def _reset(self, hidden: dict[str, Any]) -> None:
        rng = self.rng
        offset = hidden.pop("offset", None)
        if hidden:
            raise ValueError(f"peg_in_hole: the hidden condition is offset=METRES, got {hidden}")
        draw = float(rng.uniform(-MAX_OFFSET, MAX_OFFSET))
        self.offset = draw if offset is None else float(offset)
        self.peg = SceneObject(
            kind="cylinder", object_id=1, half_width=PEG_R, rest_height=PEG_LEN / 2,
            radius_mm=PEG_R * 1e3, sensor_angle=0.0, extent=np.array([PEG_R, PEG_R, PEG_LEN / 2]),
            colour=tuple(int(c) for c in rng.integers(40, 220, 3)), mass=0.02, compliance=0.0,
            table_friction=0.5,
        )  # fmt: skip
        grey = int(rng.integers(120, 200))
        self.plate = SceneObject(
            kind="box_edge", object_id=2, half_width=0.0, rest_height=PLATE[2], radius_mm=1.0,
            sensor_angle=0.0, extent=PLATE, colour=(grey, grey, grey - 20), mass=0.0,
            compliance=0.0, table_friction=0.0,
        )  # fmt: skip
        hole_r = PEG_R + CLEARANCE
        self.hole_mark = SceneObject(
            kind="box_edge", object_id=2, half_width=0.0, rest_height=0.0, radius_mm=1.0,
            sensor_angle=0.0, extent=np.array([hole_r, hole_r, 0.0005]), colour=(20, 20, 25),
            mass=0.0, compliance=0.0, table_friction=0.0,
        )  # fmt: skip
        self.hole = np.array([rng.uniform(-0.04, 0.04), rng.uniform(-0.04, 0.04), PLATE_TOP])
        # the peg's centre along the approach, relative to the TCP (it sticks out below the pads)
        self.depth_in_grip = 0.01
        self.inserted = False
        self.held = True
        self.fell = False
        self.pushed = False
        self.aim_error: float | None = None  # m, see privileged()
        self.tcp_rot = tcp_rotation(float(rng.uniform(-0.3, 0.3)), 0.0)
        jitter = rng.uniform(-START_JITTER, START_JITTER, 2) / np.sqrt(2)
        start = self.hole + np.array([*jitter, 0.0])
        self.width = 2 * (PEG_R - GRIP_MM * 1e-3)
        tip_above = float(rng.uniform(0.02, 0.04))
        self.tcp_pos = start + np.array([0, 0, tip_above + PEG_LEN / 2 + self.depth_in_grip])
        self.peg_pos = self._held_peg_pos(self.tcp_pos, self.tcp_rot)

    def _held_peg_pos(self, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        return pos + rot @ np.array([0.0, self.offset, self.depth_in_grip])

    def tip(self) -> np.ndarray:
        """The peg's lower end, world, m."""
        return self.peg_pos - np.array([0.0, 0.0, PEG_LEN / 2])

    def _physics(self, pos: np.ndarray, rot: np.ndarray, width: float, dt: float) -> None:
        load = np.zeros(3)
        if self.held:
            want = self._held_peg_pos(pos, rot)
            lateral = want[:2] - self.hole[:2]
            tip_z = want[2] - PEG_LEN / 2
            if self.aim_error is None and tip_z < PLATE_TOP:
                self.aim_error = float(np.linalg.norm(lateral))
            if self.inserted or (tip_z < PLATE_TOP and np.linalg.norm(lateral) <= CHAMFER):
                if tip_z < PLATE_TOP:
                    self.inserted = True
                if self.inserted:  # the hole guides it: a lateral error moves it on the pads
                    err = np.linalg.norm(lateral)
                    if err > CLEARANCE:
                        fix = np.zeros(3)
                        fix[:2] = -lateral * (1 - CLEARANCE / err)
                        self.offset += float((rot.T @ fix)[1])
                        load += rot.T @ fix * 200.0
                floor = PLATE_TOP - HOLE_DEPTH
            else:
                floor = PLATE_TOP if np.all(np.abs(lateral) < PLATE[:2]) else 0.0  # plate or table
            if tip_z < floor:  # blocked: the peg is pushed up the pads
                self.depth_in_grip -= floor - tip_z
                self.pushed = True
                load += rot.T @ np.array([0.0, 0.0, 1.0]) * 1e3  # far beyond friction: slip
            else:
                load += rot.T @ np.array([0.0, 0.0, -self.peg.mass * 9.81])
            self.peg_pos = self._held_peg_pos(pos, rot)
        r = rot.T @ (self.peg_pos - pos)
        d_l = PEG_R - width / 2 - r[0]
        d_r = PEG_R - width / 2 + r[0]
        on_pads = abs(r[1]) < PAD_HALF[1] and abs(r[2]) < PAD_HALF[0] + PEG_LEN / 2
        if self.held and not (on_pads and d_l > 0 and d_r > 0):
            self.held = False
            if not self.inserted:
                self.fell = True
        if not on_pads:
            d_l = d_r = -1.0
        share = 0.5 * load
        self.contacts = (
            pad_contact(self.peg, d_l, r, +1, share),
            pad_contact(self.peg, d_r, r, -1, share),
        )

    def inserted_depth(self) -> float:
        return float(PLATE_TOP - self.tip()[2]) if self.inserted else 0.0

    def _status(self) -> tuple[bool, str] | None:
        if self.inserted and self.inserted_depth() >= INSERTED:
            return True, f"inserted {self.inserted_depth() * 1e3:.0f} mm"
        if self.fell:
            return False, "dropped the peg outside the hole"
        return None

    def _scene(self):
        mark = self.hole + np.array([0.0, 0.0, 0.0005])
        extras = ((self.plate, np.array([0, 0, PLATE[2]]) + self.hole * [1, 1, 0], np.eye(3)),
                  (self.hole_mark, mark, np.eye(3)))  # fmt: skip
        # a held peg is hidden by the fingers; a released one is drawn
        return self.peg, self.peg_pos, np.eye(3), extras, not self.held

    def privileged(self) -> dict[str, Any]:
        """Also ``aim_error_m``: the tip's lateral distance from the hole's axis when it first
        came down to the plate's top (None before): inside ``CHAMFER`` it enters."""
        return {"offset_m": self.offset, "inserted_m": self.inserted_depth(), "pushed": self.pushed,
                "aim_error_m": self.aim_error}  # fmt: skip


class PegInHoleExpert:
    """Aims the peg (privileged offset) over the hole, then descends. ``blind=True`` assumes the
    peg is centred on the pads."""

    def __init__(self, env: PegInHole, blind: bool = False):
        self.env, self.blind = env, blind

    def reset(self, seed: int | None = None) -> None:
        pass

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        env = self.env
        step = SPEED / env.cfg.control_hz
        offset = 0.0 if self.blind else env.offset
        in_tcp = np.array([0.0, offset, env.depth_in_grip])
        aim = env.hole[:2] - (env.tcp_rot @ in_tcp)[:2]
        pos = env.tcp_pos.copy()
        err = aim - pos[:2]
        dist = float(np.linalg.norm(err))
        hover = PLATE_TOP + 0.008 + PEG_LEN / 2 - (env.tcp_rot @ in_tcp)[2]
        if dist > 5e-4:  # line up above the hole first
            pos[:2] += err * min(1.0, step / dist)
            pos[2] += np.clip(hover - pos[2], -step, step)
        else:
            pos[2] -= step * 0.6
        return encode_action(pos, env.tcp_rot, env.width)[None]
