"""``put_ball``: lift a slippery ball, carry it to a cup within reach and drop it in; how soft
the ball is decides how hard to squeeze it, and only the pads feel that.

The task is scoped so that the camera alone can do it in a fair share of episodes: no re-grasp
(a long multi-phase detour no vision policy learns from 150 demonstrations), the cup 11-15 cm
away (in the wrist camera's view once the ball is lifted), and a hidden condition that fails
only half the balls of a policy that cannot feel it.

Scene: a ball (``sphere``, radius 25-32 mm, a foam ball's 500 kg/m^3, so 33-69 g: the size the
camera sees gives the weight) rests on the table, lightly grasped at its equator (within
:data:`DZ_JITTER` along the approach): the commanded squeeze is :data:`START_SQUEEZE_MM` per
side whatever the ball. A cup (the catalogue's ``cup``, 45 mm inside, 6 cm high, fixed) stands
11-15 cm away. The ball is slippery: the gels' friction against it is :data:`BALL_MU` (0.12, set
per object), so holding its weight takes a firm squeeze (the two pads
hold ``2 x 0.12 x F_n``: 1.4-2.8 N per pad for these weights). The hidden condition is its
softness: ``firm`` (compliance 0.05-0.2) or ``soft`` (0.6-0.7; the ball takes that share of the
squeeze, so the same commanded squeeze presses it half as hard). The pads feel it at once: the
start's squeeze gives a soft ball about half the normal force and a shallower imprint, and
any further squeeze twice as deep an imprint on a firm ball. The camera does not: MuJoCo draws
the sphere rigid, the commanded width is the same, and the fingers' real gap differs by what
the softer contact lets them close further (0.13 mm at the start, up to 0.8 mm after a squeeze,
under a pixel: the fingers are ~10 cm from the camera, 3-4 mm a pixel at 64 px).

Nothing is scripted about the holding: lifted, the ball stays if MuJoCo's friction cones hold
its weight and the carry's accelerations, and otherwise slides down out of the pads. (Where
along the pads the ball sits is no hidden condition: between two flat parallel gels a sphere's
contact normals are the pads' normal wherever it sits, so there is no wedge to squeeze it out;
a ball held 7 mm off its equator is carried like a centred one.) Success: after the pads let go, the ball's centre inside the cup below its rim. Failure: it
comes to the table (or the cup's rim) outside, or the time limit. A ball let go is not grasped
again: the episode is decided where it lands.

The expert (privileged softness) squeezes for the ball it holds, :data:`MARGIN` x what holds its
weight (from a two-springs model of servo and contact, :func:`squeeze_for`), lifts it with its
bottom :data:`CARRY` above the rim, carries it over the cup and opens. ``blind=True`` squeezes as
if every ball were firm: it carries the firm half and drops the soft half during the lift. That
is also why a vision-only policy succeeds in a fair share: everything but the squeeze (lift,
carry to the cup it sees, open over it) is visible, and a squeeze that holds a firm ball holds
every firm ball, about half the episodes; trained on the expert's demonstrations (firm and soft
squeezes on identical images) it squeezes their mean, which also holds a few soft ones. (A
squeeze always as hard as a soft ball needs would hold both: the cost of squeezing too hard is
not modelled, and the demonstrations squeeze what each ball needs.)
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from exumi_jax.sim.physics.scene import CUP_WALL, GRIP_KP, PAD_STIFFNESS, ObjectSpec
from exumi_jax.sim.scene import SceneObject, tcp_rotation
from exumi_jax.sim.tasks.base import W_MAX, encode_action
from exumi_jax.sim.tasks.physics_env import PhysicsTaskEnv

if TYPE_CHECKING:
    import mujoco

__all__ = ["PutBall", "PutBallExpert", "SOFTNESS", "squeeze_for"]

BALL_MU = 0.12  # gel-ball friction of a soft, slippery ball
DENSITY = 500.0  # kg/m^3, a foam ball
RADIUS = (0.025, 0.032)  # m
SOFTNESS = {"firm": (0.05, 0.2), "soft": (0.6, 0.7)}  # compliance ranges
CUP_R, CUP_H = 0.045, 0.06  # m, inner radius and height
CUP_DIST = (0.11, 0.15)  # m, from the ball: clear of the open fingers, in reach
START_SQUEEZE_MM = 0.6  # commanded per side at the start: holds neither ball's weight
START_CLEARANCE = 0.002  # m per side, the start's opening around the ball
DZ_JITTER = 0.001  # m, the ball's centre off the pads' along the approach, at most
MARGIN = 1.3  # the expert's squeeze holds this many times the ball's weight
CARRY = 0.025  # m, the ball's bottom above the rim while carried
SPEED, ACCEL = 0.08, 0.2  # m/s and m/s^2: the expert's moves (ramped: the ball is slippery)
RELEASE = 0.02  # m, the expert opens to 2 r + this
SETTLE = 2  # control steps the expert holds still after squeezing
REST_SPEED = 0.01  # m/s: a ball let go slower than this for 2 control steps has come to rest
BALL, CUP = "ball", "cup"


def _digits(x):
    """``x`` (a float or ``(n,)``) to the 9 digits an MJCF keeps: the scene written into the
    compiled model is then the compiled scene to the bit (the ball's turn on its one-point grip
    is marginal: 1e-11 m at the start is 1e-5 rad a second later)."""
    if np.ndim(x) == 0:
        return float(f"{float(x):.9g}")
    return np.array([float(f"{float(v):.9g}") for v in x])


def squeeze_for(force: float, compliance: float) -> float:
    """Commanded squeeze per side (m) that presses a ball of ``compliance`` with ``force`` N
    on each pad: the finger servo (:data:`GRIP_KP`) and the ball's one contact point
    (``(1 - compliance) x`` :data:`PAD_STIFFNESS`) in series, plus the 0.15 mm the contact
    takes before its impedance is up. MuJoCo presses 5-10 % harder than this (its impedance
    rises past the model's line): on the safe side."""
    return force * (1.0 / GRIP_KP + 1.0 / (PAD_STIFFNESS * (1.0 - compliance))) + 0.00015


class PutBall(PhysicsTaskEnv):
    name = "put_ball"
    default_max_steps = 80
    conditions = {"soft": {"softness": "soft"}, "firm": {"softness": "firm"}}
    manipulated = BALL

    # one compiled scene for every episode; _configure writes the episode's ball and cup
    objects = (
        ObjectSpec("sphere", (RADIUS[1],), pad_friction=BALL_MU, name=BALL),
        ObjectSpec("cup", (CUP_R, CUP_H / 2), xy=(0.3, 0.0), name=CUP),
    )

    def _reset(self, hidden: dict[str, Any]) -> None:
        rng = self.rng
        drawn = "soft" if rng.random() < 0.5 else "firm"  # drawn always: the same scene either way
        softness = hidden.pop("softness", None) or drawn
        if hidden or softness not in SOFTNESS:
            raise ValueError(f"put_ball: the hidden condition is softness=firm|soft, got {hidden}")
        self.softness = softness
        self.compliance = float(rng.uniform(*SOFTNESS[softness]))
        r = _digits(rng.uniform(*RADIUS))
        self.ball_radius = r  # m
        self.ball_mass = _digits(DENSITY * 4 / 3 * np.pi * r**3)  # kg
        self.ball = SceneObject(
            "soft_ball", np.array([r, r, r]), tuple(int(c) for c in rng.integers(40, 220, 3))
        )
        self.cup = SceneObject(
            "cylinder",
            np.array([CUP_R + CUP_WALL, CUP_R + CUP_WALL, CUP_H / 2]),
            tuple(int(c) for c in rng.integers(40, 220, 3)),
        )
        self.ball_start = _digits([*rng.uniform(-0.05, 0.05, 2), r])
        ang, dist = rng.uniform(-np.pi, np.pi), rng.uniform(*CUP_DIST)
        self.cup_pos = _digits(
            self.ball_start * [1, 1, 0] + dist * np.array([np.cos(ang), np.sin(ang), 0])
        )
        self.tcp_rot = tcp_rotation(float(rng.uniform(-np.pi, np.pi)), 0.0)
        dz = float(rng.uniform(-DZ_JITTER, DZ_JITTER))
        self.tcp_pos = self.ball_start - self.tcp_rot @ np.array([0.0, 0.0, dz])
        self.width = 2 * (r - START_SQUEEZE_MM * 1e-3)
        self.start_width = 2 * (r + START_CLEARANCE)
        self.held, self.released, self.in_cup, self.slipped = True, False, False, False
        self.resting = 0
        self.closest_to_cup = float(np.linalg.norm(self.ball_start[:2] - self.cup_pos[:2]))
        self.let_go_height: float | None = None

    def _configure(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        r, ball = self.ball_radius, model.geom(BALL).id
        model.geom_size[ball, 0] = r
        model.geom_rbound[ball] = r  # the collision's bounding sphere and box follow the size
        model.geom_aabb[ball, 3:] = r
        body, m = model.body(BALL).id, self.ball_mass
        inertia = 0.4 * m * r**2  # a solid sphere
        model.body_subtreemass[0] += m - model.body_mass[body]
        model.body_mass[body] = model.body_subtreemass[body] = m
        model.body_inertia[body] = inertia
        # what the compiler derives from them for a free body: the pads' pairs' stiffness, the
        # solver's scaling and the integrator read them
        model.body_invweight0[body] = (1.0 / m, 1.0 / inertia)
        dof = model.body_dofadr[body]
        model.dof_invweight0[dof : dof + 6] = [1.0 / m] * 3 + [1.0 / inertia] * 3
        model.dof_M0[dof : dof + 6] = [m] * 3 + [inertia] * 3
        model.geom_rgba[ball, :3] = np.array(self.ball.colour) / 255.0
        adr = model.joint(model.body(BALL).jntadr[0]).qposadr[0]
        data.qpos[adr : adr + 3] = self.ball_start
        model.body_pos[model.body(CUP).id] = self.cup_pos
        cup_rgb = np.array(self.cup.colour) / 255.0
        for g in self.world.spec.geoms[1]:
            model.geom_rgba[model.geom(g).id, :3] = cup_rgb
        self.world.set_pad_contact(BALL, compliance=self.compliance)

    # ------------------------------------------------------------------ state from the world
    def ball_pos(self) -> np.ndarray:
        """The ball's centre ``(3,)``, world, m."""
        return self.world.object_pose(BALL)[0]

    def ball_in_tcp(self) -> np.ndarray:
        """The ball's centre in the gripper's actual TCP frame ``(3,)``, m."""
        pos, rot = self.world.tcp_pose()
        return rot.T @ (self.ball_pos() - pos)

    @property
    def weight(self) -> float:
        return float(self.ball_mass * 9.81)

    def grip_capacity(self) -> float:
        """Tangential load (N) the two pads hold before the ball slips: its friction x normal."""
        return BALL_MU * sum(max(p.state.normal_n, 0.0) for p in self.pads)

    def _sense(self, reset: bool = False) -> None:
        grips = all(self.touching(BALL))
        p, r = self.ball_pos(), self.ball_radius
        if self.held and not reset:  # slid on the gels: lifted out of the grasp, or dragged
            self.slipped = self.slipped or self.pads[0].state.slip or self.pads[1].state.slip
        if self.held and not grips and not reset:
            self.released = True
            self.let_go_height = float(p[2] - r)
        self.held = grips
        off_axis = float(np.linalg.norm(p[:2] - self.cup_pos[:2]))
        self.closest_to_cup = min(self.closest_to_cup, off_axis)
        self.in_cup = bool(off_axis < CUP_R and p[2] < CUP_H)
        still = np.linalg.norm(self.world.object_velocity(BALL)[0]) < REST_SPEED
        self.resting = self.resting + 1 if still else 0

    def _status(self) -> tuple[bool, str] | None:
        if not self.released:
            return None
        if self.in_cup:
            return True, "in the cup"
        # outside and down on the table, or come to rest elsewhere (the cup's rim)
        if self.ball_pos()[2] < self.ball_radius + 0.002 or self.resting >= 2:
            return False, "slipped out of the grasp" if self.slipped else "dropped outside the cup"
        return None

    def _scene(self):
        cup = self.cup_pos + [0, 0, CUP_H / 2]
        return self.ball, self.ball_pos(), np.eye(3), ((self.cup, cup, np.eye(3)),), True

    def privileged(self) -> dict[str, Any]:
        """Also ``dz_m`` (the ball's centre along the approach from the pads' centre while held),
        ``closest_to_cup_m`` (its least horizontal distance from the cup's axis so far; in below
        ``CUP_R``), ``let_go_height_m`` (its bottom's height when the pads let go; None before)
        and ``slipped`` (slid on the pads while lifted)."""
        dz = float(self.ball_in_tcp()[2]) if self.held else float("nan")
        return {"softness": self.softness, "compliance": self.compliance, "dz_m": dz,
                "in_cup": self.in_cup, "closest_to_cup_m": self.closest_to_cup,
                "let_go_height_m": self.let_go_height, "slipped": self.slipped}  # fmt: skip


class PutBallExpert:
    """Squeezes for the ball it holds (privileged softness), lifts, carries it over the cup and
    opens. ``blind=True`` squeezes every ball as if it were firm."""

    reads_observations = False  # privileged state only

    def __init__(self, env: PutBall, blind: bool = False, assume: float | None = None):
        self.env, self.blind = env, blind
        # the compliance the squeeze is for: the ball's (privileged), a firm ball's (blind), or
        # a fixed one (``assume``: e.g. the demonstrations' mean, a vision-only imitator's)
        self.assume = SOFTNESS["firm"][1] if blind and assume is None else assume
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self.phase, self.speed, self.held_still = "squeeze", 0.0, 0

    def _toward(self, target: np.ndarray) -> np.ndarray:
        """One control step toward ``target``, speed ramped up and down by :data:`ACCEL`."""
        env = self.env
        dt = 1.0 / env.cfg.control_hz
        err = target - env.tcp_pos
        d = float(np.linalg.norm(err))
        self.speed = min(SPEED, self.speed + ACCEL * dt, np.sqrt(2 * ACCEL * d))
        step = self.speed * dt
        if d <= max(step, 1e-4):
            self.speed = 0.0
            return target.copy()
        return env.tcp_pos + err * step / d

    def __call__(self, obs: dict[str, np.ndarray] | None) -> np.ndarray:
        env = self.env
        r = env.ball_radius
        pos, width = env.tcp_pos.copy(), env.width
        if self.phase == "squeeze":
            compliance = env.compliance if self.assume is None else self.assume
            force = MARGIN * env.weight / (2 * BALL_MU)  # per pad
            width = 2 * (r - squeeze_for(force, compliance))
            self.held_still += 1
            if self.held_still > SETTLE:
                self.phase = "lift"
        if self.phase == "lift":  # straight up: the TCP at the ball's centre, its bottom high
            target = pos.copy()
            target[2] = CUP_H + CARRY + r
            pos = self._toward(target)
            if np.allclose(pos, target):
                self.phase = "carry"
        elif self.phase == "carry":
            target = np.array([*env.cup_pos[:2], pos[2]])
            pos = self._toward(target)
            if np.allclose(pos, target):
                self.phase = "release"
        elif self.phase == "release":
            width = min(2 * r + RELEASE, W_MAX)
        return encode_action(pos, env.tcp_rot, width)[None]
