"""A simulated robot and its sensors behind the deployment loop's protocols, on simulated time.

One :class:`~exumi_jax.sim.tasks.base.TaskEnv` stands in for the arm, the gripper, the wrist
camera and both 9DTact pads; :class:`SimClock` is the loop's clock. Sleeping advances the
clock, and each control tick it crosses (``k / control_hz`` s) steps the environment once, so
a loop of minutes runs in the time the renderer takes, deterministically::

    env_cfg = TaskConfig.from_record(policy.manifest["policy"]["env"], "the artifact")
    env = make_task("pull_drawer", env_cfg)
    clock, robot, sensors = sim_rig(env, seed=0)
    loop = DeployLoop(policy, robot, sensors, clock=clock, sleep=clock.sleep)
    loop.run(200, seed=0, until=lambda: env.done)

The control step that ends at tick ``k`` executes the waypoint due nearest to ``k`` (its
``at`` plus the true ``action_s``; never a tick already passed): the robot reaches its target
at the tick, as the environment's actions are the next step's pose. A tick without one holds
the last target; a new waypoint drops those due after it (a new plan replaces the old). The observation rendered at tick ``k`` was captured
at ``k / control_hz``; a stream of latency ``L`` delivers it at ``k / control_hz + L``, stamped
with that time (the loop's latency convention: data stamped ``t`` was captured at ``t - L``).

Faults, for tests: ``latency`` (the streams' true latencies, keys of
:data:`~exumi_jax.deploy.streams.LATENCY_KEYS`; the loop corrects what its own ``latency``
says), ``jitter_s`` (each frame stamped, and delivered, later by a uniform ``[0, jitter_s)``),
``stop_at`` (a stream that delivers nothing after that time: stale), ``missing`` (a stream
that never delivers) and :class:`SlowPolicy` (simulated time passes during each plan, so
actions arrive late).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from exumi_jax.deploy.loop import plan_chunk
from exumi_jax.deploy.streams import CAMERA, LATENCY_KEYS, TACTILE, RobotState, Stamped
from exumi_jax.sim.tasks.base import TaskEnv

__all__ = ["SimClock", "SimRobot", "SimSensors", "SlowPolicy", "sim_rig"]

_EPS = 1e-9  # s: a tick at exactly the time slept to is crossed despite float rounding


def _latency(given: Mapping[str, float] | None, keys: tuple[str, ...]) -> dict[str, float]:
    """``keys`` of the latencies ``given`` (0.0 where absent); any key of LATENCY_KEYS may be
    given, so one dict serves the robot and the sensors."""
    given = dict(given or {})
    unknown = sorted(set(given) - set(LATENCY_KEYS))
    if unknown:
        raise ValueError(f"unknown latency key(s) {unknown}; expected {LATENCY_KEYS}")
    if any(not (math.isfinite(v) and v >= 0) for v in given.values()):
        raise ValueError(f"latencies are finite seconds >= 0, got {given}")
    return {k: float(given.get(k, 0.0)) for k in keys}


class SimClock:
    """Simulated seconds from ``start``: ``clock()`` reads them, ``clock.sleep(s)`` advances
    them and calls each listener ``fn(k, t)`` at every control tick ``k`` (at ``t = k / hz``)
    it crosses, in order."""

    def __init__(self, control_hz: float, start: float = 0.0):
        self.dt = 1.0 / control_hz
        self.t = float(start)
        self.tick = math.floor(self.t / self.dt + _EPS)  # the last tick passed
        self.listeners: list[Callable[[int, float], None]] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        if not seconds >= 0:
            raise ValueError(f"sleep({seconds}): a duration >= 0")
        self.advance_to(self.t + seconds)

    def advance_to(self, t: float) -> None:
        while (self.tick + 1) * self.dt <= t + _EPS:
            self.tick += 1
            self.t = max(self.t, self.tick * self.dt)
            for fn in self.listeners:
                fn(self.tick, self.t)
        self.t = max(self.t, t)


class SimRobot:
    """The arm and gripper of ``env`` (reset to episode ``seed`` at the clock's time, ``hidden``
    fixes the hidden condition): a :class:`~exumi_jax.deploy.loop.Robot`. ``latency``'s
    ``robot_s`` / ``gripper_s`` delay the pose / width readings, ``action_s`` the execution of
    each waypoint. Records ``executed`` (tick, target) and ``scheduled`` (at, tick, target)."""

    def __init__(
        self,
        env: TaskEnv,
        clock: SimClock,
        seed: int = 0,
        latency: Mapping[str, float] | None = None,
        hidden: Mapping[str, Any] | None = None,
        history: int = 256,
    ):
        if abs(clock.dt * env.cfg.control_hz - 1.0) > 1e-9:
            raise ValueError(f"the clock ticks at {1 / clock.dt:g} Hz, {env.name} steps at "
                             f"{env.cfg.control_hz:g} Hz")  # fmt: skip
        self.env, self.clock = env, clock
        self.latency = _latency(latency, ("robot_s", "gripper_s", "action_s"))
        obs = env.reset(seed, **dict(hidden or {}))
        self.history: deque[tuple[float, dict[str, np.ndarray]]] = deque(maxlen=history)
        self.history.append((clock(), obs))  # (capture time, observation)
        self.pending: dict[int, np.ndarray] = {}  # tick -> target
        self.hold = env.current_action()
        self.executed: list[tuple[int, np.ndarray]] = []
        self.scheduled: list[tuple[float, int, np.ndarray]] = []
        self.stopped = False
        clock.listeners.append(self._tick)

    def schedule(self, target: np.ndarray, at: float) -> None:
        target = np.asarray(target, np.float32)
        if target.shape != (10,) or not np.isfinite(target).all():
            raise ValueError(f"a waypoint is (10,) finite (pos, rot6d, width), got {target}")
        if self.stopped:
            raise RuntimeError("the robot was stopped; it takes no more waypoints")
        due = at + self.latency["action_s"]
        tick = max(round(due / self.clock.dt), self.clock.tick + 1)
        for k in [k for k in self.pending if k >= tick]:  # a new plan replaces the old
            del self.pending[k]
        self.pending[tick] = target
        self.scheduled.append((float(at), tick, target))

    def stop(self) -> None:
        self.stopped = True
        self.pending.clear()

    def _tick(self, k: int, t: float) -> None:
        if self.stopped or self.env.done:
            return
        target = self.pending.pop(k, None)
        self.hold = self.hold if target is None else target
        obs, _, _ = self.env.step(self.hold)
        self.executed.append((k, self.hold))
        self.history.append((t, obs))

    def delivered(
        self,
        latency: float,
        until: float = math.inf,
        jitter: Callable[[float], float] | None = None,
    ) -> tuple[float, dict] | None:
        """``(stamp, observation)`` of the newest observation delivered by now (and by
        ``until``): stamped its capture time + ``latency`` (+ ``jitter(capture time)``), and
        delivered at its stamp; None before the first."""
        horizon = min(self.clock(), until)
        for captured, obs in reversed(self.history):
            stamp = captured + latency + (jitter(captured) if jitter else 0.0)
            if stamp <= horizon + _EPS:
                return stamp, obs
        return None

    def state(self) -> RobotState | None:
        pose, width = (self.delivered(self.latency[k]) for k in ("robot_s", "gripper_s"))
        if pose is None or width is None:  # the first readings are still on their way
            return None
        (pose_t, pose), (width_t, wobs) = pose, width
        return RobotState(pose["robot0_eef_pos"], pose["robot0_eef_rot_axis_angle"], pose_t,
                          float(wobs["robot0_gripper_width"][0]), width_t)  # fmt: skip


class SimSensors:
    """The wrist camera and both pads (``tactile_combined``) of a :class:`SimRobot`'s
    environment: a :class:`~exumi_jax.deploy.loop.Sensors`. ``latency``: ``camera_s``,
    ``tactile_s``; ``jitter_s``, ``stop_at`` ({stream: time s}), ``missing`` (stream names):
    the faults of the module docstring."""

    def __init__(
        self,
        robot: SimRobot,
        latency: Mapping[str, float] | None = None,
        jitter_s: float = 0.0,
        stop_at: Mapping[str, float] | None = None,
        missing: tuple[str, ...] = (),
        seed: int = 0,
    ):
        self.robot = robot
        lat = _latency(latency, ("camera_s", "tactile_s"))
        self.latency = {CAMERA: lat["camera_s"], TACTILE: lat["tactile_s"]}
        for name in (*(stop_at or {}), *missing):
            if name not in self.latency:
                raise ValueError(f"unknown stream {name!r}; the sensors are {list(self.latency)}")
        self.jitter_s, self.stop_at, self.missing = jitter_s, dict(stop_at or {}), set(missing)
        self.seed = seed

    def frames(self) -> dict[str, Stamped | None]:
        out: dict[str, Stamped | None] = {}
        for i, (name, latency) in enumerate(self.latency.items()):
            if name in self.missing:
                out[name] = None
                continue
            jitter = (lambda t, i=i: self._jitter(i, t)) if self.jitter_s else None
            got = self.robot.delivered(latency, self.stop_at.get(name, math.inf), jitter)
            out[name] = None if got is None else Stamped(got[0], got[1][name])
        return out

    def _jitter(self, stream: int, captured: float) -> float:
        """The same frame keeps its delay: seeded by the stream and the capture tick."""
        tick = round(captured / self.robot.clock.dt)
        return float(np.random.default_rng([self.seed, stream, tick]).uniform(0, self.jitter_s))


class SlowPolicy:
    """``policy`` whose every plan takes ``seconds`` of simulated time (the world goes on
    meanwhile), so the first actions of each chunk arrive late."""

    def __init__(self, policy: Any, clock: SimClock, seconds: float):
        self.policy, self.clock, self.seconds = policy, clock, seconds

    def __getattr__(self, name: str) -> Any:
        return getattr(self.policy, name)

    def plan_from(self, observations: list[dict[str, np.ndarray]]) -> np.ndarray:
        chunk = plan_chunk(self.policy, observations)
        self.clock.sleep(self.seconds)
        return chunk


def sim_rig(
    env: TaskEnv,
    seed: int = 0,
    latency: Mapping[str, float] | None = None,
    hidden: Mapping[str, Any] | None = None,
    **faults: Any,
) -> tuple[SimClock, SimRobot, SimSensors]:
    """``(clock, robot, sensors)`` over ``env`` at episode ``seed``; ``latency`` for both,
    ``faults`` (``jitter_s``, ``stop_at``, ``missing``) for the sensors."""
    clock = SimClock(env.cfg.control_hz)
    robot = SimRobot(env, clock, seed, latency, hidden)
    return clock, robot, SimSensors(robot, latency, seed=seed, **faults)
