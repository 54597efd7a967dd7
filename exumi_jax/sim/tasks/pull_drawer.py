"""``pull_drawer``: open a drawer whose hidden load decides how it must be pulled.

Scene: a drawer (a tray on rails, opening along world -y) with a vertical cylindrical knob on
top. The episode starts with the knob held lightly between the pads (the knob's axis runs along
the pads' u axis). The drawer's load is hidden: ``light`` (little friction and damping) or
``heavy`` (high friction and damping). The camera sees the same scene either way.

Physics per step: the drawer resists a pull at speed ``v`` with ``F(v) = F_res + c v``; the
pads hold at most ``mu (F_n,left + F_n,right)`` (the gel model's friction and normal forces).
If the pull asks for more, the knob slips in the grip (the drawer moves only as fast as the
grip can drag it, and the pads report slip and saturated shear); once the knob's centre leaves
the pads the grip is lost and the episode fails.

With the light starting grip a light drawer opens at a fast pull; a heavy one slips at once.
The expert pulls fast; when the pads slip (the privileged slip flag: what the shear on the pads
shows) it stops, squeezes harder (re-grip) and pulls slowly. A vision-only policy sees the knob
lag only once it has slipped several millimetres, too late. Success: opened >= 6 cm within the
time limit. What the script does not rule out: always squeezing hard and pulling slowly opens
both; the demonstrations do not do that, so a policy that imitates them has to feel the load.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from exumi_jax.sim.scene import PAD_HALF, SceneObject, pad_contact, tcp_rotation
from exumi_jax.sim.tasks.base import TaskEnv, encode_action

__all__ = ["PullDrawer", "PullDrawerExpert", "LOADS"]

PULL = np.array([0.0, -1.0, 0.0])  # world direction the drawer opens
OPEN_TO = 0.06  # m, success
TRAVEL = 0.12  # m, the rails' end
PLAY = 0.005  # m, sideways play of the drawer on its rails
# (resistance N, damping N s / m): light opens easily at speed, heavy needs a firm slow pull
LOADS = {"light": (1.0, 10.0), "heavy": (24.0, 600.0)}
TRAY = np.array([0.07, 0.05, 0.02])  # half extents, m
KNOB_HEIGHT = 0.03  # m, above the tray
LIGHT_GRIP_MM = (0.5, 0.7)  # gel penetration of the starting grip (holds 11-20 N)
FIRM_GRIP_MM = 1.5  # holds 54-63 N
FAST, SLOW = 0.06, 0.02  # m/s, the expert's pull speeds


class PullDrawer(TaskEnv):
    name = "pull_drawer"
    default_max_steps = 70
    conditions = {"light": {"load": "light"}, "heavy": {"load": "heavy"}}

    def _reset(self, hidden: dict[str, Any]) -> None:
        rng = self.rng
        load = hidden.pop("load", None) or ("heavy" if rng.random() < 0.5 else "light")
        if hidden or load not in LOADS:
            raise ValueError(f"pull_drawer: hidden conditions are load=light|heavy, got {hidden}")
        self.load = load
        self.f_res, self.damping = LOADS[load]
        r = float(rng.uniform(0.006, 0.008))
        colour = tuple(int(c) for c in rng.integers(40, 220, size=3))
        self.knob = SceneObject(
            kind="cylinder", object_id=1, half_width=r, rest_height=0.0, radius_mm=r * 1e3,
            sensor_angle=0.0, extent=np.array([r, r, KNOB_HEIGHT / 2]), colour=colour,
            mass=0.0, compliance=0.0, table_friction=0.0,
        )  # fmt: skip
        self.tray = SceneObject(
            kind="box_edge", object_id=2, half_width=0.0, rest_height=TRAY[2], radius_mm=1.0,
            sensor_angle=0.0, extent=TRAY, colour=tuple(int(c) for c in rng.integers(40, 220, 3)),
            mass=0.0, compliance=0.0, table_friction=0.0,
        )  # fmt: skip
        self.origin = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.0])
        self.s = 0.0
        self.play = np.zeros(3)  # the knob's sideways offset from its rails (lateral play), m
        self.slipped = False
        self.lost = False
        self.held = True
        yaw = float(rng.normal(0.0, 0.1))
        self.tcp_rot = tcp_rotation(yaw, 0.0)
        grip = float(rng.uniform(*LIGHT_GRIP_MM)) * 1e-3
        self.width = 2 * (r - grip)
        offset = self.tcp_rot @ np.array([0.0, rng.uniform(-1e-3, 1e-3), 0.0])
        # the pads' centre 1.5 cm below the knob's top
        self.tcp_pos = self._knob_pos() + np.array([0, 0, KNOB_HEIGHT / 2 - 0.015]) - offset
        self.r_rel = self.tcp_rot.T @ (self._knob_pos() - self.tcp_pos)

    def _knob_pos(self) -> np.ndarray:
        """Centre of the knob, world, m."""
        top = np.array([0.0, 0.0, 2 * TRAY[2] + KNOB_HEIGHT / 2])
        return self.origin + self.s * PULL + self.play + top

    def _force(self, v: float) -> float:
        """Force (N, along the pull) the drawer needs to move at ``v`` m/s."""
        if abs(v) < 1e-6:
            return 0.0
        return float(np.sign(v) * (self.f_res + self.damping * abs(v)))

    def _physics(self, pos: np.ndarray, rot: np.ndarray, width: float, dt: float) -> None:
        force = 0.0
        if self.held and dt > 0:
            # where a rigid grip would take the knob: along the rails the drawer follows if the
            # grip holds the force; sideways it follows within its play; up and down the pads
            # slide along the knob's axis
            move = pos + rot @ self.r_rel - self._knob_pos()
            side = move - (move @ PULL) * PULL
            side[2] = 0.0
            self.play = np.clip(self.play + side, -PLAY, PLAY)
            ds_want = float(np.clip(self.s + float(move @ PULL), 0.0, TRAVEL)) - self.s
            need, cap = self._force(ds_want / dt), self.grip_capacity()
            if abs(need) <= cap:
                ds, force = ds_want, need
            else:  # the grip drags the drawer as fast as its friction allows; the knob slips
                v = max((cap - self.f_res) / self.damping, 0.0)
                ds = float(np.sign(ds_want)) * min(v * dt, abs(ds_want))
                force = float(np.sign(ds_want)) * cap * 1.05  # more than friction holds: slip
                self.slipped = True
            self.s = float(np.clip(self.s + ds, 0.0, TRAVEL))
        r = rot.T @ (self._knob_pos() - pos)
        d_l = self.knob.half_width - width / 2 - r[0]
        d_r = self.knob.half_width - width / 2 + r[0]
        on_pads = abs(r[1]) < PAD_HALF[1] and abs(r[2]) < PAD_HALF[0] + KNOB_HEIGHT / 2
        grips = on_pads and d_l > 0 and d_r > 0
        if self.held and not grips:
            self.held, self.lost = False, True
        if not on_pads:
            d_l = d_r = -1.0
        self.r_rel = r
        # the knob pulls the pads back toward the closed drawer, half on each pad
        load = rot.T @ (-PULL * force) * 0.5
        self.contacts = (
            pad_contact(self.knob, d_l, r, +1, load),
            pad_contact(self.knob, d_r, r, -1, load),
        )

    def _status(self) -> tuple[bool, str] | None:
        if self.s >= OPEN_TO:
            return True, f"opened {self.s * 100:.1f} cm"
        if self.lost:
            return False, "slipped off the knob" if self.slipped else "let go of the knob"
        return None

    def _scene(self):
        knob = self._knob_pos()
        tray = self.origin + self.s * PULL + np.array([0.0, 0.0, TRAY[2]])
        return self.knob, knob, np.eye(3), ((self.tray, tray, np.eye(3)),), True

    def privileged(self) -> dict[str, Any]:
        return {"load": self.load, "opened_m": self.s, "slipped": self.slipped}


class PullDrawerExpert:
    """Scripted expert with privileged slip sensing: pull fast; on slip, re-grip firmly and pull
    slowly. ``blind=True`` never reacts (what a policy without touch can do by script)."""

    def __init__(self, env: PullDrawer, blind: bool = False):
        self.env, self.blind = env, blind
        self.regrip = 0  # control steps into the re-grip

    def reset(self, seed: int | None = None) -> None:
        self.regrip = 0

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        env = self.env
        hz = env.cfg.control_hz
        width = env.width
        if env.slipped and not self.blind:
            self.regrip += 1
        if 0 < self.regrip <= 3:  # stop and squeeze
            width = 2 * (env.knob.half_width - FIRM_GRIP_MM * 1e-3)
            return encode_action(env.tcp_pos, env.tcp_rot, width)[None]
        speed = SLOW if self.regrip else FAST
        if env.steps == 0:
            speed *= 0.5  # start smoothly
        pos = env.tcp_pos + PULL * speed / hz
        return encode_action(pos, env.tcp_rot, width)[None]
