"""Drive a robot with an exported policy through the deployment loop (UMI's ``eval_real``).

    python -m experiments.run_robot artifact=DIR robot=sim [task=pull_drawer] steps=300 \\
        out=OUT [seed=S] [max_stale_s=0.5] [latency.camera_s=0.1 ...] [sim_latency.camera_s=0.1]

Runs :class:`exumi_jax.deploy.DeployLoop` for ``steps`` control periods (fewer when the episode
ends or the loop stops the robot) and writes ``OUT/run.json``: ``control_steps``,
``dropped_late_actions``, ``stopped`` (null, or why the robot was stopped), the loop's
``overhead_ms`` and the policy's ``policy_ms`` (median, p99), the latencies used and, when the
episode ended, the task's ``success`` and ``reason``.

``robot=sim`` (the only robot here): the simulated task of the artifact (its renderer
settings; ``task=`` must match what it was trained on, or, for a policy trained on a recorded
dataset, names the simulated task of a dry run of the loop) on simulated time
(:mod:`exumi_jax.sim.robot`), so a run takes the time the renderer and the policy take.
``latency.*`` overrides the artifact's latencies (``config.json`` ``policy_data.latency``; the
loop's correction), ``sim_latency.*`` sets the simulated streams' true ones.

A lab drives its own robot with an adapter of about fifty lines behind the protocols of
:mod:`exumi_jax.deploy.loop` (every timestamp on the loop's clock, ``time.monotonic``)::

    from exumi_jax import deploy, geometry

    class MyRobot:                       # deploy.Robot
        def __init__(self, arm, gripper):
            self.arm, self.gripper = arm, gripper
        def state(self):
            pose, t_pose = self.arm.tcp_pose()          # (4, 4) in the task frame, m; s
            width, t_width = self.gripper.width()       # m; s
            return deploy.RobotState.from_matrix(pose, t_pose, width, t_width)
        def schedule(self, target, at):                 # (10,): pos m, rot6d, width m
            rot = geometry.rot6d_to_mat(target[3:9])     # first two rows -> (3, 3)
            self.arm.schedule_waypoint(target[:3], rot, at)
            self.gripper.schedule_waypoint(target[9], at)
        def stop(self):
            self.arm.stop(); self.gripper.stop()

    class MySensors:                     # deploy.Sensors
        def __init__(self, camera, left, right):        # e.g. hw.tactile_camera.TactileCamera
            self.camera, self.left, self.right = camera, left, right
        def frames(self):
            return {"camera0_rgb": self.camera.latest(),        # Stamped(t, (S, S, 3) RGB)
                    "tactile_left_raw": self.left.latest(),     # Stamped(t, (480, 640, 3) BGR)
                    "tactile_right_raw": self.right.latest()}

    policy = deploy.load("artifacts/pull_drawer")
    loop = deploy.DeployLoop(policy, MyRobot(arm, gripper), MySensors(cam, left, right))
    print(loop.run(steps=600, seed=0))

(each ``latest()`` returns the newest ``Stamped(t, frame)`` a capture thread keeps, e.g. of
``TactileCamera.read()``; ``schedule_waypoint`` stands for the arm's own interpolating
controller, as UMI's ``RTDEInterpolationController.schedule_waypoint``.)
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from exumi_jax.cli import hydra_entry_point
from exumi_jax.sim.tasks import TASKS
from exumi_jax.sim.tasks.demos import EVAL_SEED

ROBOTS = ("sim",)


@dataclass
class Latency:
    """Latencies in seconds (see :mod:`exumi_jax.deploy.streams`); None = the artifact's."""

    camera_s: float | None = None
    tactile_s: float | None = None
    robot_s: float | None = None
    gripper_s: float | None = None
    action_s: float | None = None

    def __post_init__(self) -> None:
        bad = {k: v for k, v in asdict(self).items() if v is not None and not v >= 0}
        if bad:
            raise ValueError(f"latencies are seconds >= 0, got {bad}")

    def given(self) -> dict[str, float]:
        return {k: v for k, v in asdict(self).items() if v is not None}


@dataclass
class RunRobotConfig:
    """``artifact`` (an exported policy), ``robot`` (``sim``), ``task`` (empty = the
    artifact's), ``steps`` (control periods at most), ``out`` (the folder of ``run.json``),
    ``seed`` (the episode's and the policy's; default the first evaluation seed),
    ``control_hz`` (None = the artifact's), ``max_stale_s`` (the oldest a stream's newest data
    may be), ``latency`` (the loop's corrections; unset = the artifact's), ``sim_latency`` (the
    simulated streams' true latencies; unset = 0)."""

    artifact: str = "???"
    robot: str = "sim"
    task: str = ""
    steps: int = 300
    out: str = "???"
    seed: int = EVAL_SEED
    control_hz: float | None = None
    max_stale_s: float = 0.5
    latency: Latency = field(default_factory=Latency)
    sim_latency: Latency = field(default_factory=Latency)

    def __post_init__(self) -> None:
        p = []
        if self.robot not in ROBOTS:
            p.append(f"robot must be one of {ROBOTS} (a lab writes its own adapter, see "
                     f"experiments/run_robot.py), got {self.robot!r}")  # fmt: skip
        if self.task and self.task not in TASKS:
            p.append(f"task must be one of {sorted(TASKS)}, got {self.task!r}")
        if self.steps < 1:
            p.append(f"steps must be >= 1, got {self.steps}")
        if not self.max_stale_s > 0:
            p.append(f"max_stale_s must be > 0 s, got {self.max_stale_s}")
        if self.control_hz is not None and not 0 < self.control_hz <= 1000:
            p.append(f"control_hz must be in (0, 1000] Hz, got {self.control_hz}")
        if p:
            raise ValueError("invalid run_robot config: " + "; ".join(p))


def run(cfg: RunRobotConfig) -> dict:
    from exumi_jax import deploy
    from exumi_jax.sim.robot import sim_rig
    from exumi_jax.sim.tasks import TaskConfig, make_task

    policy = deploy.load(cfg.artifact)
    if not isinstance(policy, deploy.Policy):
        raise ValueError(f"{cfg.artifact} holds a {policy.manifest['kind']}, not a policy")
    p = policy.manifest["policy"]
    task = cfg.task or p["task"]
    if p["task"] not in TASKS:  # trained on a recorded dataset: a dry run of the loop in sim
        if not cfg.task:
            raise ValueError(f"{cfg.artifact} was trained on the dataset {p['task']!r}, not a "
                             f"simulated task: give task= (one of {sorted(TASKS)}) for a dry run")  # fmt: skip
        print(f"{cfg.artifact}: trained on the dataset {p['task']!r}; a dry run of the loop "
              f"on the simulated {task} (its successes say nothing of the policy)")  # fmt: skip
    elif task != p["task"]:
        raise ValueError(f"{cfg.artifact} was trained on {p['task']!r}, not {task!r}")
    env = make_task(task, TaskConfig.from_record(p["env"], f"{cfg.artifact} (manifest policy.env)"))
    clock, robot, sensors = sim_rig(env, cfg.seed, cfg.sim_latency.given())
    loop = deploy.DeployLoop(
        policy, robot, sensors, clock=clock, sleep=clock.sleep, control_hz=cfg.control_hz,
        latency=cfg.latency.given(), max_stale_s=cfg.max_stale_s,
    )  # fmt: skip
    result = loop.run(cfg.steps, seed=cfg.seed, until=lambda: env.done)
    info = env.info()
    result = {
        "artifact": str(Path(cfg.artifact).resolve()),
        "robot": cfg.robot,
        "task": task,
        "seed": cfg.seed,
        **result,
        "episode_ended": bool(env.done),
        "success": bool(info["success"]) if env.done else None,
        "reason": info["reason"] if env.done else None,
        "env_steps": int(info["steps"]),
    }
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").write_text(json.dumps(result, indent=1) + "\n")
    oh, pm = ({k: v if v is not None else float("nan") for k, v in result[x].items()}
              for x in ("overhead_ms", "policy_ms"))  # fmt: skip
    ending = (f"episode ended: {'success' if result['success'] else 'failure'} "
              f"({result['reason']})" if env.done else "episode still running")  # fmt: skip
    print(
        f"{task} seed {cfg.seed} on robot={cfg.robot}: {result['control_steps']} control steps, "
        f"{result['plans']} plans, {result['dropped_late_actions']} late actions dropped; "
        f"{ending}; stopped: {result['stopped']}\n"
        f"loop overhead median {oh['median']:.2f} ms (p99 {oh['p99']:.2f}); policy median "
        f"{pm['median']:.1f} ms (p99 {pm['p99']:.1f}) per plan"
    )
    print(f"run.json: {out / 'run.json'}")
    return result


main = hydra_entry_point("run_robot", RunRobotConfig, run, code=2)

if __name__ == "__main__":
    main()
