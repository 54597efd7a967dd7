"""``put_ball``: put a soft ball into a cup; a grasp off the ball's equator squeezes it out.

Scene: a soft ball just grasped and lifted a few centimetres, and a cup 12-18 cm away. The grasp
height is hidden: the ball's centre sits ``dz`` along the approach axis from the pads' centre
(up to +-10 mm) while the TCP pose is the same. The camera looks down the approach axis, so
``dz`` barely changes its view (the ball is a little further or nearer), while the imprint on
the pads moves along u with it.

Physics (a wedge with low friction): held off-centre, the pads' squeeze has a component
``F_n tan(theta)``, ``sin(theta) = dz / r``, pushing the ball out; above ``tan(theta) > MU``
the ball creeps out of the grip once it is lifted (the pads slip), faster the further out it
is, and falls when its centre leaves the pads. On the table, the table holds it. Opening the
gripper releases it: above the cup's opening it drops in (success); anywhere else more than
``LAND_H`` (2 cm) above the table it falls (failure); on the table or just above it, it lands
and stays there (and may be grasped again).

The expert knows ``dz``: if the grasp is off-centre it sets the ball down, lets go, moves the
pads to the ball's equator and grasps again, then carries the ball over the cup and opens. ``blind=True`` carries
it straight away.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from exumi_jax.sim.scene import OBJECT_KINDS, PAD_HALF, SceneObject, pad_contact, tcp_rotation
from exumi_jax.sim.tasks.base import TaskEnv, encode_action

__all__ = ["PutBall", "PutBallExpert"]

MU = 0.12  # ball-gel friction of a soft, slippery ball
CREEP = 0.06  # m/s per unit of tan(theta) - MU, how fast the ball is squeezed out
MAX_DZ = 0.010  # m, hidden grasp height offset
CUP_R, CUP_H = 0.045, 0.06  # m, inner radius and height of the cup
LIFT = 0.03  # m, how far above the cup's rim the expert carries the ball's bottom
SPEED = 0.08  # m/s, the expert's transport speed
SQUEEZE_MM = (0.6, 0.9)  # gel penetration of the grasp
LAND_H = 0.02  # m: let go with its bottom this close to the table, the ball lands and stays


class PutBall(TaskEnv):
    name = "put_ball"
    default_max_steps = 90
    conditions = {"grasp_high": {"dz": -0.008}, "grasp_low": {"dz": 0.008}}

    def _reset(self, hidden: dict[str, Any]) -> None:
        rng = self.rng
        dz = hidden.pop("dz", None)
        if hidden:
            raise ValueError(f"put_ball: the hidden condition is dz=METRES, got {hidden}")
        r = float(rng.uniform(0.025, 0.032))
        self.ball = SceneObject(
            kind="soft_ball", object_id=OBJECT_KINDS.index("soft_ball"), half_width=r,
            rest_height=r, radius_mm=r * 1e3, sensor_angle=0.0, extent=np.array([r, r, r]),
            colour=tuple(int(c) for c in rng.integers(40, 220, 3)),
            mass=float(rng.uniform(0.05, 0.15)), compliance=float(rng.uniform(0.5, 0.7)),
            table_friction=0.5,
        )  # fmt: skip
        self.cup = SceneObject(
            kind="cylinder", object_id=1, half_width=0.0, rest_height=CUP_H / 2, radius_mm=1.0,
            sensor_angle=0.0, extent=np.array([CUP_R + 0.003, CUP_R + 0.003, CUP_H / 2]),
            colour=tuple(int(c) for c in rng.integers(40, 220, 3)), mass=0.0, compliance=0.0,
            table_friction=0.0,
        )  # fmt: skip
        self.tcp_pos = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.0])
        self.tcp_pos[2] = rng.uniform(0.045, 0.055)
        ang, dist = rng.uniform(-np.pi, np.pi), rng.uniform(0.12, 0.18)
        self.cup_pos = self.tcp_pos * [1, 1, 0] + dist * np.array([np.cos(ang), np.sin(ang), 0])
        draw = float(rng.uniform(-MAX_DZ, MAX_DZ))
        self.dz = draw if dz is None else float(dz)
        self.tcp_rot = tcp_rotation(float(rng.uniform(-np.pi, np.pi)), 0.0)
        squeeze = float(rng.uniform(*SQUEEZE_MM)) * 1e-3 / (1 - self.ball.compliance)
        self.width = 2 * (r - squeeze)
        # just lifted: the TCP pose does not depend on dz, the ball's place on the pads does
        self.r_rel = np.array([0.0, 0.0, self.dz])
        self.ball_pos = self.tcp_pos + self.tcp_rot @ self.r_rel
        self.held, self.released, self.in_cup = True, False, False
        self.closest_to_cup = float(np.linalg.norm(self.ball_pos[:2] - self.cup_pos[:2]))
        self.let_go_height: float | None = None  # m, see privileged()

    @property
    def dz_safe(self) -> float:
        """Largest off-centre grasp (m) that holds: ``tan(theta) = MU``."""
        return self.ball.half_width * np.sin(np.arctan(MU))

    def _physics(self, pos: np.ndarray, rot: np.ndarray, width: float, dt: float) -> None:
        r_ball = self.ball.half_width
        load = np.zeros(3)
        if self.held:
            lifted = self.ball_pos[2] > r_ball + 1e-3
            dz = float(self.r_rel[2])
            tan = abs(dz) / np.sqrt(max(r_ball**2 - dz**2, 1e-12))
            if lifted and tan > MU:  # squeezed out along the approach axis
                self.r_rel[2] += np.sign(dz) * CREEP * (tan - MU) * dt
                load[2] += np.sign(dz) * 50.0  # far beyond what the pads hold: they slip
            elif lifted:
                load += rot.T @ np.array([0.0, 0.0, -self.ball.mass * 9.81])
            self.ball_pos = pos + rot @ self.r_rel
            if self.ball_pos[2] < r_ball:  # the table stops it: it moves up on the pads
                self.ball_pos[2] = r_ball
                self.r_rel = rot.T @ (self.ball_pos - pos)
        r = rot.T @ (self.ball_pos - pos)
        d_l = r_ball - width / 2 - r[0]
        d_r = r_ball - width / 2 + r[0]
        on_pads = abs(r[1]) < PAD_HALF[1] + 0.5 * r_ball and abs(r[2]) < 0.7 * r_ball
        grips = on_pads and d_l > 0 and d_r > 0
        if self.held and not grips:
            self.held = False
            if self.let_go_height is None:
                self.let_go_height = float(self.ball_pos[2] - r_ball)
            if self.ball_pos[2] > r_ball + LAND_H:  # it falls
                self._drop()
            else:  # a soft ball let go just above the table lands there (and may be re-grasped)
                self.ball_pos[2] = r_ball
        elif not self.held and not self.released and grips:
            self.held = True  # grasped again on the table
            self.r_rel = r.copy()
        if not on_pads:
            d_l = d_r = -1.0
        off_cup = float(np.linalg.norm(self.ball_pos[:2] - self.cup_pos[:2]))
        self.closest_to_cup = min(self.closest_to_cup, off_cup)
        self.contacts = (
            pad_contact(self.ball, d_l, r, +1, 0.5 * load),
            pad_contact(self.ball, d_r, r, -1, 0.5 * load),
        )

    def _drop(self) -> None:
        self.released = True
        off_axis = np.linalg.norm(self.ball_pos[:2] - self.cup_pos[:2])
        above_rim = self.ball_pos[2] - self.ball.half_width > CUP_H - 0.005
        self.in_cup = bool(above_rim and off_axis < CUP_R - 0.6 * self.ball.half_width)
        rest = CUP_H * 0.2 + self.ball.half_width if self.in_cup else self.ball.half_width
        self.ball_pos = np.array([self.ball_pos[0], self.ball_pos[1], rest])

    def _status(self) -> tuple[bool, str] | None:
        if self.released:
            return (True, "in the cup") if self.in_cup else (False, "dropped outside the cup")
        return None

    def _scene(self):
        return self.ball, self.ball_pos, np.eye(3), ((self.cup, self.cup_pos + [0, 0, CUP_H / 2],
                                                       np.eye(3)),), True  # fmt: skip

    def privileged(self) -> dict[str, Any]:
        """Also ``closest_to_cup_m`` (the ball's least horizontal distance from the cup's axis
        so far; it goes in below ``CUP_R - 0.6 r``) and ``let_go_height_m`` (its bottom's height
        above the table when the pads first let it go, None while they have not; above
        ``LAND_H`` outside the cup it falls)."""
        return {"dz_m": float(self.r_rel[2]) if self.held else self.dz, "in_cup": self.in_cup,
                "closest_to_cup_m": self.closest_to_cup, "let_go_height_m": self.let_go_height}  # fmt: skip


class PutBallExpert:
    """Re-grasps at the equator when the grasp is off-centre (privileged ``dz``), then carries
    the ball over the cup and opens. ``blind=True`` carries it straight away."""

    def __init__(self, env: PutBall, blind: bool = False):
        self.env, self.blind = env, blind
        self.phase = "check"

    def reset(self, seed: int | None = None) -> None:
        self.phase = "check"

    def _toward(self, target: np.ndarray, speed: float) -> np.ndarray:
        env = self.env
        step = speed / env.cfg.control_hz
        err = target - env.tcp_pos
        d = float(np.linalg.norm(err))
        return env.tcp_pos + (err if d <= step else err * step / d)

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        env = self.env
        r = env.ball.half_width
        rot, width = env.tcp_rot, env.width
        pos = env.tcp_pos
        if self.phase == "check":
            off = abs(float(env.r_rel[2])) > 0.6 * env.dz_safe
            self.phase = "set_down" if off and not self.blind else "lift"
            self.grip_width = env.width
        if self.phase == "set_down":  # until the table holds the ball
            pos = self._toward(pos - [0.0, 0.0, env.ball_pos[2] - r + 0.002], 3 * SPEED)
            if env.ball_pos[2] <= r + 1e-4:
                self.phase = "open"
        elif self.phase == "open":
            width = min(2 * r + 0.01, 0.1)
            if env.width >= width - 1e-4:
                self.phase = "recentre"
        elif self.phase == "recentre":
            target = env.ball_pos.copy()  # the pads' centre on the ball's equator
            pos = self._toward(target, 0.05)
            width = env.width
            if np.linalg.norm(target - pos) < 1e-4:
                self.phase = "close"
        elif self.phase == "close":
            width = self.grip_width
            if abs(env.width - width) < 1e-4 and env.held:
                self.phase = "lift"
        elif self.phase == "lift":
            above = np.array([*env.ball_pos[:2] - (env.ball_pos - pos)[:2], 0.0])
            above[2] = pos[2] + (CUP_H + LIFT + r - env.ball_pos[2])
            pos = self._toward(above, SPEED)
            if np.linalg.norm(above - pos) < 1e-4:
                self.phase = "carry"
        elif self.phase == "carry":
            target = pos + np.array([*(env.cup_pos[:2] - env.ball_pos[:2]), 0.0])
            pos = self._toward(target, SPEED)
            if np.linalg.norm(target - pos) < 1e-4:
                self.phase = "release"
        elif self.phase == "release":
            width = min(2 * r + 0.01, 0.1)
        return encode_action(pos, rot, width)[None]
