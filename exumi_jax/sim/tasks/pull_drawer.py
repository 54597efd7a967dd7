"""``pull_drawer``: open a drawer whose hidden load decides how it must be pulled.

A drawer (the catalogue's ``knob``: a tray on a slide joint opening along world -y, a vertical
cylindrical knob on top) stands on the table; the episode starts with the knob held lightly
between the pads (the knob's axis along the pads' u). The load is hidden: ``light`` or
``heavy``, the drawer joint's friction loss (N) and damping (N s/m), so the camera sees the same
scene either way.

Nothing is scripted about the slip: the pads hold what MuJoCo's friction cones hold (``0.9 x``
the two pads' normal force), and a pull that needs more drags the knob across the gels
(``mj_step``'s contact solution, reported as ``PadContact.state.slip``); once the knob's centre
leaves the pads or a pad loses it, the grip is lost and the episode fails. Success: opened
>= 6 cm within the time limit.

The numbers, from MuJoCo's knob grip (about half of a commanded per-side squeeze goes into the
gel, 5 N per mm of it on each pad, at the knob's two contact points per pad; the grip holds
``0.9 x 2 x 5 N/mm x`` the gel's share, whatever the knob's radius):

- the starting grip: 1.6-2 mm commanded per side, 0.8-1 mm in the gel, holding 14-18 N;
- the firm re-grip: 4 mm commanded, 2 mm in the gel, holding 36 N;
- ``light``: 1 N + 10 N s/m (1.6 N at the fast pull, a tenth of what the light grip holds);
  ``heavy``: 22 N + 150 N s/m: more than the light grip holds at any speed, 25 N at the slow
  pull (69 % of the firm grip's hold).

The expert tugs (1 mm in the first step), then pulls fast (6 cm/s); when the knob slips in the
grip (the privileged slip state: MuJoCo's sliding speed at the pads, or the knob off its grasp
point by > 1 mm) it stops, squeezes firmly for 0.3 s and pulls slowly (2 cm/s). The blind
script never reacts: it opens a light drawer and loses a heavy one's knob in a few steps. The
tug is short because the wrist camera does see a drawer that stays behind: after the 1 mm tug
a heavy drawer lags the grip by 1 mm (camera frames differ by < half their noise; a 3 mm
first step would leave it 3 mm behind, about the camera's noise level), while the pads feel
the load at once. What the script does not rule out: always squeezing hard and pulling slowly
opens both; the demonstrations do not do that, so a policy that imitates them has to feel the
load.

The drawer has no sideways play on its rails: nothing here moves sideways (the expert pulls
along the rails).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from exumi_jax.sim.physics.scene import TRAY, ObjectSpec
from exumi_jax.sim.scene import PAD_HALF, SceneObject, tcp_rotation
from exumi_jax.sim.tasks.base import encode_action
from exumi_jax.sim.tasks.physics_env import PhysicsTaskEnv

if TYPE_CHECKING:
    import mujoco

__all__ = ["PullDrawer", "PullDrawerExpert", "LOADS"]

PULL = np.array([0.0, -1.0, 0.0])  # world direction the drawer opens
OPEN_TO = 0.06  # m, success
TRAVEL = 0.12  # m, the rails' end
# (friction loss N, damping N s / m) of the drawer's slide joint
LOADS = {"light": (1.0, 10.0), "heavy": (22.0, 150.0)}
KNOB_RADIUS = (0.006, 0.008)  # m
KNOB_HALF = 0.015  # m, half the knob's height above the tray
LIFT = 0.0005  # m, the tray's float over the table (the catalogue's drawer)
LIGHT_SQUEEZE_MM = (1.6, 2.0)  # commanded per side: 0.8-1 mm in the gel, holds 14-18 N
FIRM_SQUEEZE_MM = 4.0  # 2 mm in the gel, holds 36 N
CLEARANCE = 0.001  # m per side: the start's opening around the knob
SLIP_LAG = 0.001  # m, the knob off its grasp point on the pads: it has slipped
TUG, FAST, SLOW = 0.01, 0.06, 0.02  # m/s, the expert's first step and pull speeds
DRAWER = "drawer"  # the body, joint and knob geom (the tray is "drawer_tray")


class PullDrawer(PhysicsTaskEnv):
    name = "pull_drawer"
    default_max_steps = 70
    conditions = {"light": {"load": "light"}, "heavy": {"load": "heavy"}}
    manipulated = DRAWER

    # one compiled scene for every episode: the knob at its largest radius (its bounding
    # volume), the load and colours zero / neutral; _configure writes the episode's
    objects = (
        ObjectSpec("knob", (KNOB_RADIUS[1], KNOB_HALF), mass=0.3, travel=TRAVEL, name=DRAWER),
    )

    def _reset(self, hidden: dict[str, Any]) -> None:
        rng = self.rng
        load = hidden.pop("load", None) or ("heavy" if rng.random() < 0.5 else "light")
        if hidden or load not in LOADS:
            raise ValueError(f"pull_drawer: hidden conditions are load=light|heavy, got {hidden}")
        self.load = load
        self.f_res, self.damping = LOADS[load]
        r = float(rng.uniform(*KNOB_RADIUS))
        self.knob_radius = r
        knob_rgb, tray_rgb = (tuple(int(c) for c in rng.integers(40, 220, size=3)) for _ in "kt")
        self.knob = SceneObject("cylinder", np.array([r, r, KNOB_HALF]), knob_rgb)
        self.tray = SceneObject("box_edge", np.array(TRAY), tray_rgb)
        self.origin = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), LIFT])
        self.tcp_rot = tcp_rotation(float(rng.normal(0.0, 0.1)), 0.0)
        squeeze = float(rng.uniform(*LIGHT_SQUEEZE_MM)) * 1e-3
        self.width = 2 * (r - squeeze)
        self.start_width = 2 * (r + CLEARANCE)
        offset = self.tcp_rot @ np.array([0.0, rng.uniform(-1e-3, 1e-3), 0.0])
        # the pads' centre at the knob's centre, up to the offset along the pads' v
        knob = self.origin + np.array([0.0, 0.0, 2 * TRAY[2] + KNOB_HALF])
        self.tcp_pos = knob - offset
        self.slipped, self.lost, self.held = False, False, False

    def _configure(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        model.body_pos[model.body(DRAWER).id] = self.origin
        dof = model.joint(DRAWER).dofadr[0]
        model.dof_frictionloss[dof] = self.f_res
        model.dof_damping[dof] = self.damping
        knob = model.geom(DRAWER).id
        r = self.knob_radius
        model.geom_size[knob, :2] = (r, KNOB_HALF)
        # the collision's bounding sphere and box follow the size (what the compiler derives)
        model.geom_rbound[knob] = np.hypot(r, KNOB_HALF)
        model.geom_aabb[knob, 3:] = (r, r, KNOB_HALF)
        model.geom_rgba[knob, :3] = np.array(self.knob.colour) / 255.0
        model.geom_rgba[model.geom(f"{DRAWER}_tray").id, :3] = np.array(self.tray.colour) / 255.0

    # ------------------------------------------------------------------ state from the world
    def knob_in_tcp(self) -> np.ndarray:
        """The knob's centre in the gripper's actual TCP frame ``(3,)``, m."""
        pos, rot = self.world.tcp_pose()
        return rot.T @ (self.world.data.geom(DRAWER).xpos - pos)

    @property
    def opened(self) -> float:
        """The drawer's opening, m."""
        return self.world.joint_position(DRAWER)

    def _sense(self, reset: bool = False) -> None:
        r = self.knob_in_tcp()
        grips = all(self.touching(DRAWER)) and abs(r[1]) < PAD_HALF[1]
        if reset:
            self.grasp_point = r
        elif self.held:
            # slipping now (MuJoCo's sliding speed at the pads) or slid off its grasp point
            lag = float(np.linalg.norm((r - self.grasp_point)[1:]))  # in the pads' plane
            sliding = self.pads[0].state.slip or self.pads[1].state.slip
            self.slipped = self.slipped or sliding or lag > SLIP_LAG
        if self.held and not grips:
            self.lost = True
        if grips and not self.held:  # a grasp that closes after the reset (settle_steps = 0)
            self.grasp_point = r
        self.held = grips

    def _status(self) -> tuple[bool, str] | None:
        opened = self.opened
        if opened >= OPEN_TO:
            return True, f"opened {opened * 100:.1f} cm"
        if self.lost:
            return False, "slipped off the knob" if self.slipped else "let go of the knob"
        return None

    def _scene(self):
        d = self.world.data
        tray = d.geom(f"{DRAWER}_tray").xpos.copy()
        return (
            self.knob,
            d.geom(DRAWER).xpos.copy(),
            np.eye(3),
            ((self.tray, tray, np.eye(3)),),
            True,
        )

    def privileged(self) -> dict[str, Any]:
        return {"load": self.load, "opened_m": self.opened, "slipped": self.slipped}


class PullDrawerExpert:
    """Scripted expert with privileged slip sensing: pull fast; on slip, re-grip firmly and pull
    slowly. ``blind=True`` never reacts (what a policy without touch can do by script)."""

    reads_observations = False  # privileged state only

    def __init__(self, env: PullDrawer, blind: bool = False):
        self.env, self.blind = env, blind
        self.regrip = 0  # control steps into the re-grip

    def reset(self, seed: int | None = None) -> None:
        self.regrip = 0

    def __call__(self, obs: dict[str, np.ndarray] | None) -> np.ndarray:
        env = self.env
        hz = env.cfg.control_hz
        width = env.width
        if env.slipped and not self.blind:
            self.regrip += 1
        if 0 < self.regrip <= 3:  # stop and squeeze
            width = 2 * (env.knob_radius - FIRM_SQUEEZE_MM * 1e-3)
            return encode_action(env.tcp_pos, env.tcp_rot, width)[None]
        speed = SLOW if self.regrip else FAST
        if env.steps == 0:
            speed = TUG  # feel the load before pulling
        pos = env.tcp_pos + PULL * speed / hz
        return encode_action(pos, env.tcp_rot, width)[None]
