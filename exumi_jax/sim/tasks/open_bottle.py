"""``open_bottle``: unscrew a cap whose hidden tightness decides the grip.

A bottle stands fixed on the table (the catalogue's ``cap``: a bottle, a neck and the cap on a
hinge about the bottle's +z axis); the episode starts with the cap held lightly between the
pads, top-down, the TCP's approach along the bottle's axis. Opening is turning the cap about
+z (anticlockwise seen from above): the TCP turns about its approach axis, in strokes of at
most 90 degrees (a wrist's comfortable range), with a release, a turn back open and a re-grasp
in between. Success: the cap turned by :data:`TARGET_RAD` (one full turn, five strokes) within
the time limit; the episode fails once the TCP leaves the cap (:data:`LEAVE` from its grasp
point).

The hidden condition is the cap's friction, ``tight`` or ``loose``: the hinge's friction loss
(N m) and damping (N m s / rad). A cap turns the same to the camera either way (a plain
cylinder turned about its axis; the camera draws no thread or label), but the pads feel it as
the torsional shear of the grasp: the cap's resisting torque ``T`` is a couple on the two pads,
tangential forces ``+- T / (2 r)`` along the pads' v (opposite on the two pads, signed by the
turn), up to the grip's friction limit ``0.9 x 2 F_n r``. Past it the pads slide round the cap
(``mj_step``'s contact solution, reported as ``PadContact.state.slip``) and the cap stays put.

The numbers, from MuJoCo's cap grip (about half of a commanded per-side squeeze goes into the
gel; the cap's side touches each pad at two points; a grip turns the cap up to
``0.9 x 2 F_n r``, and once the pads slide round the cap their normal force rises by about a
third, so a sliding grip drags harder than a holding one holds):

- cap radius 13-16 mm (its half height 9 mm), grasped 1-3 mm above its centre, so the pads
  reach 0-2 mm past the cap's lower edge, over a neck 4-5 mm narrower than the cap;
- the light grip: 1.4-1.6 mm commanded per side, 7-9 N per pad, holding 0.17-0.25 N m and
  dragging 0.23-0.33 N m when it slides;
- the firm grip: 4.5 mm per side, 24 N per pad, holding 0.55-0.69 N m;
- ``loose``: 0.03 N m + 0.005 N m s / rad (a quarter of the weakest light grip's hold at the
  turn's speed); ``tight``: 0.4 N m + 0.01 N m s / rad: 1.2x what the strongest light grip
  drags, 77 % of the weakest firm grip's hold at the turn's speed.

The cap weighs :data:`CAP_MASS` 0.2 kg (its turning inertia, 2.6e-5 kg m^2, stands in for the
thread's and the hand's coupling to it). A 20 g cap's 3e-6 kg m^2 is too light for MuJoCo's
soft friction: the pads' friction acts as a damper of a few tens of ms on a body that light,
and a loose cap lagged a turn's start by 1.2 mm at its rim (read as slip) with a fifth of the
grip's friction in use. The hinge carries the cap's weight, so the mass changes nothing else.

The expert turns 0.05 rad in the first step (it feels the cap before turning), then 0.25 rad
per step (2.5 rad/s); when the cap slips in the grip (the privileged slip state: MuJoCo's
sliding speed at the pads while they squeeze, or the cap lagging the wrist's turn by > 1 mm at
its rim since the grasp) it stops, squeezes firmly for 0.3 s and grips firmly from then on.
The blind script never reacts: it opens a loose cap and slides its grip round a tight one for
the whole episode (creep and drag turn that by < 0.15 rad).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from exumi_jax.sim.physics.scene import BOTTLE, NECK, ObjectSpec
from exumi_jax.sim.scene import SceneObject, tcp_rotation
from exumi_jax.sim.tasks.base import encode_action
from exumi_jax.sim.tasks.physics_env import PhysicsTaskEnv

if TYPE_CHECKING:
    import mujoco

__all__ = ["OpenBottle", "OpenBottleExpert", "CAPS", "TARGET_RAD", "STROKE_RAD"]

# (friction loss N m, damping N m s / rad) of the cap's hinge
CAPS = {"loose": (0.03, 0.005), "tight": (0.4, 0.01)}
TARGET_RAD = 2 * np.pi  # success: one full turn
STROKE_RAD = np.pi / 2  # the wrist's turn per grasp, at most
CAP_RADIUS = (0.013, 0.016)  # m
CAP_HALF = 0.009  # m, half the cap's height
CAP_MASS = 0.2  # kg: its turning inertia stands in for the thread's (see the module's notes)
NECK_RATIO = 0.7  # the neck's radius, of the cap's: 4-5 mm in, off a firm grip's pads
GRASP_ABOVE = (0.001, 0.003)  # m, the TCP above the cap's centre: the pads off the neck
LIGHT_SQUEEZE_MM = (1.4, 1.6)  # commanded per side: 7-9 N per pad
FIRM_SQUEEZE_MM = 4.5  # 24 N per pad
CLEARANCE = 0.002  # m per side: the opening around the cap at the start and on release
SLIP_LAG = 0.001  # m, the cap's rim behind the pads since the grasp: it has slipped
LEAVE = 0.03  # m, the TCP this far from its grasp point: it has left the cap
TUG, TURN, RETURN = 0.05, 0.25, np.pi / 4  # rad per control step: feel, turn, turn back open
CAP = "cap"  # the cap's body, joint and geom; the bottle is "cap_bottle", its neck "cap_neck"


def _yaw(rot: np.ndarray) -> float:
    """The TCP's turn about the world z (``tcp_rotation``'s yaw), rad."""
    return float(np.arctan2(rot[1, 0], rot[0, 0]))


class OpenBottle(PhysicsTaskEnv):
    name = "open_bottle"
    default_max_steps = 90
    conditions = {"loose": {"cap": "loose"}, "tight": {"cap": "tight"}}
    manipulated = CAP

    # one compiled scene for every episode: the cap at its largest radius (its bounding volume),
    # the friction and colours zero / neutral; _configure writes the episode's
    objects = (ObjectSpec("cap", (CAP_RADIUS[1], CAP_HALF), mass=CAP_MASS, name=CAP),)

    def _reset(self, hidden: dict[str, Any]) -> None:
        rng = self.rng
        cap = hidden.pop("cap", None) or ("tight" if rng.random() < 0.5 else "loose")
        if hidden or cap not in CAPS:
            raise ValueError(f"open_bottle: hidden conditions are cap=tight|loose, got {hidden}")
        self.cap = cap
        self.friction, self.damping = CAPS[cap]
        r = float(rng.uniform(*CAP_RADIUS))
        self.cap_radius = r
        cap_rgb, bottle_rgb = (tuple(int(c) for c in rng.integers(40, 220, size=3)) for _ in "cb")
        self.cap_obj = SceneObject("cylinder", np.array([r, r, CAP_HALF]), cap_rgb)
        self.bottle = SceneObject(
            "cylinder", np.array([BOTTLE[0], BOTTLE[0], BOTTLE[1]]), bottle_rgb
        )
        self.origin = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.0])
        self.cap_centre = self.origin + np.array([0.0, 0.0, 2 * BOTTLE[1] + 2 * NECK + CAP_HALF])
        self.tcp_rot = tcp_rotation(float(rng.uniform(-np.pi / 4, np.pi / 4)), 0.0)
        # on the bottle's axis (a turn about the approach turns the cap in place), a little high
        self.tcp_pos = self.cap_centre + np.array([0.0, 0.0, rng.uniform(*GRASP_ABOVE)])
        self.light_squeeze = float(rng.uniform(*LIGHT_SQUEEZE_MM)) * 1e-3
        self.width = 2 * (r - self.light_squeeze)
        self.start_width = 2 * (r + CLEARANCE)
        self.grasp_point = self.tcp_pos.copy()
        self.slipped, self.held = False, False

    def _configure(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        model.body_pos[model.body(f"{CAP}_bottle").id] = self.origin
        dof = model.joint(CAP).dofadr[0]
        model.dof_frictionloss[dof] = self.friction
        model.dof_damping[dof] = self.damping
        r = self.cap_radius
        for geom, radius in ((CAP, r), (f"{CAP}_neck", NECK_RATIO * r)):
            g = model.geom(geom).id
            half = model.geom_size[g, 1]
            model.geom_size[g, 0] = radius
            # the collision's bounding sphere and box follow the size (what the compiler derives)
            model.geom_rbound[g] = np.hypot(radius, half)
            model.geom_aabb[g, 3:5] = radius
        model.geom_rgba[model.geom(CAP).id, :3] = np.array(self.cap_obj.colour) / 255.0
        for geom in (f"{CAP}_bottle", f"{CAP}_neck"):
            model.geom_rgba[model.geom(geom).id, :3] = np.array(self.bottle.colour) / 255.0

    # ------------------------------------------------------------------ state from the world
    @property
    def turned(self) -> float:
        """The cap's turn about the bottle's +z since the reset, rad (opening is positive)."""
        return self.world.joint_position(CAP)

    def wrist_yaw(self) -> float:
        """The gripper's actual turn about the world z, rad (continuous over the episode)."""
        return self._wrist_turns + _yaw(self.world.tcp_pose()[1])

    def _sense(self, reset: bool = False) -> None:
        # the wrist's yaw unwrapped across +-pi (a policy may turn it further than the expert)
        raw = _yaw(self.world.tcp_pose()[1])
        if reset:
            self._wrist_turns, self._last_yaw = 0.0, raw
        jump = raw - self._last_yaw
        self._wrist_turns -= 2 * np.pi * np.round(jump / (2 * np.pi))
        self._last_yaw = raw
        grips = all(self.touching(CAP))
        yaw, turned = self.wrist_yaw(), self.turned
        if grips and (reset or not self.held):  # a (re-)grasp: the cap's place on the pads
            self.grasp_yaw, self.grasp_turned = yaw, turned
        elif grips:
            # slipping now (MuJoCo's sliding speed at the pads) or slid round since the grasp
            lag = abs((yaw - self.grasp_yaw) - (turned - self.grasp_turned)) * self.cap_radius
            sliding = self.pads[0].state.slip or self.pads[1].state.slip
            squeezing = self.width < 2 * self.cap_radius  # not letting go (a release slides)
            self.slipped = self.slipped or bool(squeezing and (sliding or lag > SLIP_LAG))
        self.held = grips

    def _status(self) -> tuple[bool, str] | None:
        turned = self.turned
        if turned >= TARGET_RAD:
            return True, f"turned the cap {np.rad2deg(turned):.0f} deg"
        if np.linalg.norm(self.world.tcp_pose()[0] - self.grasp_point) > LEAVE:
            return False, "left the cap"
        return None

    def _scene(self):
        d = self.world.data
        # the cap drawn unturned: a plain cylinder looks the same at any turn
        return (
            self.cap_obj,
            d.geom(CAP).xpos.copy(),
            np.eye(3),
            ((self.bottle, d.geom(f"{CAP}_bottle").xpos.copy(), np.eye(3)),),
            True,
        )

    def privileged(self) -> dict[str, Any]:
        return {"cap": self.cap, "turned_rad": self.turned, "slipped": self.slipped}


class OpenBottleExpert:
    """Scripted expert with privileged slip sensing: turn in strokes of :data:`STROKE_RAD`
    (release, turn back open, re-grasp in between) with the light grip; on slip, squeeze firmly
    and grip firmly from then on. ``blind=True`` never reacts (what a script without touch
    does: one grip for every cap)."""

    reads_observations = False  # privileged state only

    def __init__(self, env: OpenBottle, blind: bool = False):
        self.env, self.blind = env, blind
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self.phase, self.count = "turn", 0  # phase; control steps into a grasp
        self.stroke = 0.0  # the wrist's commanded turn in this stroke, rad
        self.yaw: float | None = None  # the commanded yaw, rad (continuous)
        self.firm, self.regrip = False, 0

    def _grip(self) -> float:
        env = self.env
        squeeze = FIRM_SQUEEZE_MM * 1e-3 if self.firm else env.light_squeeze
        return 2 * (env.cap_radius - squeeze)

    def __call__(self, obs: dict[str, np.ndarray] | None) -> np.ndarray:
        env = self.env
        if self.yaw is None:
            self.yaw = _yaw(env.tcp_rot)
        if self.phase == "turn" and env.slipped and not self.blind and not self.firm:
            self.firm, self.regrip = True, 3  # stop and squeeze
        width = self._grip()
        if self.regrip:
            self.regrip -= 1
        elif self.phase == "turn":
            step = TUG if env.steps == 0 else TURN
            step = min(step, STROKE_RAD - self.stroke)
            self.yaw += step
            self.stroke += step
            if self.stroke >= STROKE_RAD - 1e-9:
                self.phase = "release"
        elif self.phase == "release":  # open around the cap where the stroke ended
            width = 2 * (env.cap_radius + CLEARANCE)
            self.phase = "return"
        elif self.phase == "return":  # turn back, open
            width = 2 * (env.cap_radius + CLEARANCE)
            step = min(RETURN, self.stroke)
            self.yaw -= step
            self.stroke -= step
            if self.stroke <= 1e-9:
                self.phase, self.count = "grasp", 0
        else:  # grasp: close and let the grip settle for two steps
            self.count += 1
            if self.count >= 2:
                self.phase, self.count, self.stroke = "turn", 0, 0.0
        return encode_action(env.tcp_pos, tcp_rotation(self.yaw, 0.0), width)[None]
