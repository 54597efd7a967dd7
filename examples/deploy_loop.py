"""Drive a simulated task at 10 Hz through an exported policy artifact alone.

The policy comes from the artifact (``exumi_jax.deploy``: jax + numpy, no model code); only
the simulator that stands in for the robot comes from ``exumi_jax.sim``. On a robot, replace
``env.reset`` / ``env.step`` by your camera, tactile, pose and gripper drivers and send
``action`` (absolute TCP position m, rot6d = first two rows of the rotation matrix, width m)
to the arm::

    python -m experiments.export checkpoint=runs/policy_pull_drawer_direct out=artifacts/drawer
    python examples/deploy_loop.py artifacts/drawer --episodes 50
    python examples/deploy_loop.py artifacts/drawer --episodes 50 \\
        --compare runs/eval/pull_drawer_policy_pull_drawer_direct/eval.json
    python examples/deploy_loop.py artifacts/drawer --episodes 2 --realtime   # hold 10 Hz

Episodes use the evaluation seeds of ``experiments.eval_policy`` (1,000,000 ...), so the
success rate is comparable seed by seed with ``--compare``. Prints the success rate, the
per-step latency of ``policy(obs)`` (re-planning steps and the others) against the control
period, and writes ``--out`` (default ``ARTIFACT_deploy_eval.json`` beside the artifact).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from exumi_jax import deploy


def run_episode(policy: deploy.Policy, env, seed: int, realtime: bool) -> dict:
    """One episode at the artifact's control rate; the latency of every ``policy(obs)``."""
    period = 1.0 / policy.control_hz
    obs = env.reset(seed)
    policy.reset(seed)
    latency, replans = [], []
    done, info = False, env.info()
    next_tick = time.perf_counter()
    while not done:
        plans = policy.plans
        t0 = time.perf_counter()
        action = policy({k: np.asarray(obs[k])[None] for k in policy.spec})[0]
        latency.append(time.perf_counter() - t0)
        replans.append(policy.plans > plans)
        obs, done, info = env.step(action[None])  # the robot: send action, read sensors
        if realtime:  # hold the control rate, as a robot loop does
            next_tick += period
            time.sleep(max(0.0, next_tick - time.perf_counter()))
    lat = np.asarray(latency) * 1e3
    plan = np.asarray(replans)
    return {"seed": seed, "success": bool(info["success"]), "reason": info["reason"],
            "steps": int(info["steps"]), "plan_ms": lat[plan].tolist(),
            "step_ms": lat[~plan].tolist(), "overruns": int(np.sum(lat > period * 1e3))}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("artifact", help="an artifact directory written by experiments.export")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1_000_000, help="the first episode's seed")
    ap.add_argument("--realtime", action="store_true", help="sleep to hold the control rate")
    ap.add_argument("--compare", help="an eval.json of experiments.eval_policy on the same run")
    ap.add_argument("--out", help="where to write the results (default ARTIFACT_deploy_eval.json)")
    args = ap.parse_args()

    policy = deploy.load(args.artifact)
    if not isinstance(policy, deploy.Policy):
        raise SystemExit(f"{args.artifact} holds a {policy.manifest['kind']}, not a policy")
    from exumi_jax.sim.tasks import TaskConfig, make_task  # the stand-in for the robot

    p = policy.manifest["policy"]
    env = make_task(p["task"], TaskConfig.from_record(p["env"], f"{args.artifact} (manifest)"))
    print(f"{policy}: {p['task']}, touch {p['tactile']}, {p['control_hz']:g} Hz, executes "
          f"{policy.action_execute} of {p['action_horizon']} actions per plan")  # fmt: skip
    results = []
    for i in range(args.episodes):
        r = run_episode(policy, env, args.seed + i, args.realtime)
        results.append(r)
        wins = sum(x["success"] for x in results)
        print(f"  seed {r['seed']}: {'success' if r['success'] else 'failure'} ({r['reason']}, "
              f"{r['steps']} steps); {wins}/{len(results)} so far", flush=True)  # fmt: skip
    plan = np.concatenate([r["plan_ms"] for r in results])
    step = np.concatenate([r["step_ms"] for r in results])
    wins = sum(r["success"] for r in results)
    summary = {
        "artifact": str(Path(args.artifact).resolve()),
        "task": p["task"],
        "episodes": args.episodes,
        "seed": args.seed,
        "successes": wins,
        "success_rate": wins / args.episodes,
        "latency_ms": {
            "plan_median": float(np.median(plan)),
            "plan_p99": float(np.percentile(plan, 99)),
            "step_median": float(np.median(step)) if len(step) else None,
        },  # fmt: skip
        "period_ms": 1e3 / p["control_hz"],
        "overruns": int(sum(r["overruns"] for r in results)),
        "outcomes": results,
    }
    print(f"success {wins}/{args.episodes} = {wins / args.episodes:.0%}; policy(obs) median "
          f"{np.median(plan):.1f} ms when it re-plans (p99 {np.percentile(plan, 99):.1f}), "
          f"{np.median(step):.2f} ms otherwise; {summary['overruns']} steps over the "
          f"{summary['period_ms']:.0f} ms period")  # fmt: skip
    if args.compare:
        ref = json.loads(Path(args.compare).read_text())
        theirs = {o["seed"]: o["success"] for o in ref["outcomes"]}
        same = [r["seed"] for r in results if theirs.get(r["seed"]) == r["success"]]
        common = [r["seed"] for r in results if r["seed"] in theirs]
        summary["compare"] = {"eval_json": args.compare, "seeds": len(common),
                              "same_outcome": len(same),
                              "eval_success_rate": ref["success_rate"]}  # fmt: skip
        print(f"eval_policy on the run: {ref['successes']}/{ref['episodes']} = "
              f"{ref['success_rate']:.0%}; the same outcome on {len(same)} of {len(common)} "
              "common seeds")  # fmt: skip
    art = Path(args.artifact).resolve()
    out = Path(args.out) if args.out else art.with_name(art.name + "_deploy_eval.json")
    out.write_text(json.dumps(summary, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
