"""The simulated tasks: control steps/s, and the success rates of the expert, the blind script
and the random floor.

Speed: the scripted expert's episodes (seeds 0, 1, ...) at the default TaskConfig (tactile 32
px, camera 64 px), until ``--steps`` control steps have run; ``env.step`` (the MuJoCo physics,
both pads' frames, the wrist camera, the labels) and ``env.reset`` are timed apart. Each task
with its MuJoCo camera (the default) and with the scene.py camera (the no-OpenGL fallback).

Rates (``--rates N``): the expert, its blind variant and the random floor on seeds 0 .. N-1
(the hidden condition drawn per seed), with the per-condition split (peg_in_hole: the offset
within / beyond the chamfer and play, 4.5 mm) and the mean episode length. put_ball also runs
the expert squeezing every ball for the conditions' mean compliance: what an imitator that
cannot feel the softness converges to (the mean of the demonstrations' squeezes).

Runs on one core (the first of the process's affinity; ``--all-cores`` keeps them all):

    python benchmarks/tasks.py [--task all|pull_drawer|peg_in_hole|put_ball|open_bottle]
        [--steps 400] [--rates 50]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from exumi_jax.sim.tasks import TASKS, TaskConfig, make_expert, make_task
from exumi_jax.sim.tasks.peg_in_hole import CHAMFER, CLEARANCE
from exumi_jax.sim.tasks.put_ball import SOFTNESS
from exumi_jax.sim.tasks.rollout import Outcome, RandomController, rollout

# the privileged key of each categorical hidden condition (peg_in_hole's is continuous)
CONDITION = {"pull_drawer": "load", "put_ball": "softness", "open_bottle": "cap"}


def cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown"


def speed(env, expert, steps: int) -> dict[str, float]:
    """Expert episodes until ``steps`` control steps: steps/s of ``env.step`` alone and with
    the resets, ms per reset."""
    env.reset(10_000)  # warm-up: compile the scene, open the camera's context
    step_s = reset_s = 0.0
    n = episodes = seed = 0
    while n < steps:
        t = time.perf_counter()
        env.reset(seed)
        expert.reset(seed)
        reset_s += time.perf_counter() - t
        episodes += 1
        done = False
        while not done and n < steps:
            action = expert(None)
            t = time.perf_counter()
            _, done, _ = env.step(action)
            step_s += time.perf_counter() - t
            n += 1
        seed += 1
    return {
        "steps": n,
        "episodes": episodes,
        "step_per_s": n / step_s,
        "with_resets_per_s": n / (step_s + reset_s),
        "reset_ms": 1e3 * reset_s / episodes,
    }


def _condition(env, outcome: Outcome) -> str:
    if env.name in CONDITION:
        return str(outcome.final[CONDITION[env.name]])
    env.reset(outcome.seed)  # the offset drawn (the chamfer moves the peg on the pads)
    return "within" if abs(env.offset_drawn) < CHAMFER + CLEARANCE else "beyond"


def rates(task: str, episodes: int) -> None:
    env = make_task(task, TaskConfig())
    controllers = {
        "expert": make_expert(env),
        "blind": make_expert(env, blind=True),
        "random": RandomController(env),
    }
    if task == "put_ball":
        mean = float(np.mean([np.mean(r) for r in SOFTNESS.values()]))
        controllers[f"mean c={mean:.2f}"] = TASKS[task][1](env, assume=mean)
    for name, controller in controllers.items():
        out = [rollout(env, controller, s)[0] for s in range(episodes)]
        groups: dict[str, list[bool]] = {}
        for o in out:
            groups.setdefault(_condition(env, o), []).append(o.success)
        split = ", ".join(f"{k} {sum(v)}/{len(v)}" for k, v in sorted(groups.items()))
        wins = sum(o.success for o in out)
        length = np.mean([o.steps for o in out])
        print(f"  {name:12s} {wins}/{episodes} = {wins / episodes:5.0%}  {split}; "
              f"{length:.0f} steps/episode")  # fmt: skip
    env.close()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", choices=[*sorted(TASKS), "all"], default="all")
    ap.add_argument("--steps", type=int, default=400, help="control steps timed (0: no timing)")
    ap.add_argument("--rates", type=int, default=0, help="seeds for the success rates (0: none)")
    ap.add_argument("--all-cores", action="store_true", help="do not pin to one core")
    args = ap.parse_args()
    if not args.all_cores:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    print(f"CPU: {cpu_model()}; {os.cpu_count()} cores visible, affinity {os.sched_getaffinity(0)}")
    cfg = TaskConfig()
    for task in sorted(TASKS) if args.task == "all" else [args.task]:
        if args.steps:
            print(f"{task}, expert episodes, tactile {cfg.tactile_resolution} px, "
                  f"camera {cfg.rgb_resolution} px, {args.steps} control steps each")  # fmt: skip
            for camera in ("mujoco", "scene"):
                env = make_task(task, cfg, camera=camera)
                r = speed(env, make_expert(env), args.steps)
                print(f"  {camera + ' camera':14s} {r['step_per_s']:7.1f} steps/s, "
                      f"{r['with_resets_per_s']:7.1f} with resets ({r['reset_ms']:.1f} ms per "
                      f"reset, {r['episodes']} episodes)")  # fmt: skip
                env.close()
        if args.rates:
            print(f"  {task}: success over seeds 0..{args.rates - 1} (default config):")
            t = time.perf_counter()
            rates(task, args.rates)
            print(f"  ({time.perf_counter() - t:.0f} s)")
    print(f"numpy {np.__version__}")


if __name__ == "__main__":
    main()
