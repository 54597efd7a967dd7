"""Demonstrations and evaluation on the simulated tasks.

:func:`collect_demos` runs a task's scripted expert and writes its *successful* episodes to a
dataset store with the schema of every dataset (``camera0_rgb``, ``tactile_combined``, poses,
width, ``timestamp`` at the control rate, the ``sim_*`` labels); the attributes record the task,
its config, every seed tried and why a failed one was left out (nothing is dropped silently).
:func:`evaluate` runs any controller on fixed seeds and writes ``eval.json`` with the success
rate, its 95 % Wilson interval, per-episode outcomes, and a few rollout GIFs.

Seeds: demonstrations use ``seed, seed + 1, ...``; evaluation defaults to seeds from
``EVAL_SEED`` (1,000,000) on, so evaluation scenes are never training scenes.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from exumi_jax.data.replace import staged_output
from exumi_jax.data.store import create_dataset
from exumi_jax.sim.physics.objects import OBJECT_KINDS
from exumi_jax.sim.tasks import TaskConfig, make_expert, make_task
from exumi_jax.sim.tasks.rollout import episode_arrays, rollout, save_gif

__all__ = ["collect_demos", "evaluate", "wilson_interval", "EVAL_SEED"]

EVAL_SEED = 1_000_000
T0 = 1.7e9  # s, board-clock epoch of the first frame (as the synthetic play data)


def collect_demos(
    task: str,
    out: str | os.PathLike,
    episodes: int = 150,
    seed: int = 0,
    env_cfg: TaskConfig | None = None,
    overwrite: bool = False,
    progress: bool = True,
    max_tries: float = 2.0,
) -> dict[str, Any]:
    """Write ``episodes`` successful expert demonstrations of ``task`` (a key of
    :data:`~exumi_jax.sim.tasks.TASKS`) to a new store ``out``.

    Tries seeds ``seed, seed + 1, ...`` until ``episodes`` succeeded; raises if that needs more
    than ``max_tries * episodes`` seeds (an expert that fails that often is a bug). Returns a
    summary (also stored in the dataset attributes).
    """
    if seed + max_tries * episodes >= EVAL_SEED:
        raise ValueError(f"demonstration seeds must stay below the evaluation seeds {EVAL_SEED}")
    env = make_task(task, env_cfg)
    expert = make_expert(env)
    out = Path(out)
    tried: list[dict[str, Any]] = []
    frames = 0
    with staged_output(out, overwrite=overwrite) as tmp:
        store = create_dataset(tmp, attrs=_attrs(env))
        bar = tqdm(total=episodes, desc=f"demos {task}", unit="episode", disable=not progress)
        s = seed
        while store.num_episodes < episodes:
            if len(tried) >= max_tries * episodes:
                raise RuntimeError(
                    f"{task}: the expert succeeded on {store.num_episodes} of {len(tried)} seeds "
                    f"from {seed}; failures: {[t for t in tried if not t['success']][:5]}"
                )
            outcome, obs = rollout(env, expert, s, record=True)
            tried.append(outcome.to_dict())
            if outcome.success:
                ep = episode_arrays(obs)
                n = len(obs)
                ep["timestamp"] = T0 + 3600.0 * s + np.arange(n) / env.cfg.control_hz
                store.append_episode(ep)
                frames += n
                bar.update(1)
            s += 1
        bar.close()
        failed = [t for t in tried if not t["success"]]
        summary = {
            "task": task,
            "episodes": episodes,
            "frames": frames,
            "seconds": frames / env.cfg.control_hz,
            "seeds_tried": len(tried),
            "expert_success_rate": episodes / len(tried),
            "left_out": [{"seed": t["seed"], "reason": t["reason"]} for t in failed],
        }
        store.set_attrs(summary=summary, demos=tried)
    return {"path": str(out), **summary}


def _attrs(env) -> dict[str, Any]:
    r = env.renderer
    return {
        "source": "sim_task",
        "task": env.name,
        "task_config": asdict(env.cfg),
        "fps": env.cfg.control_hz,
        "object_kinds": list(OBJECT_KINDS),  # sim_object_id indexes the MuJoCo catalogue
        "tactile": {
            "representation": ["grey", "brighter", "darker"],
            "scale": r.cfg.tactile_scale,
            "layout": "left | right side by side, resized to resolution x resolution",
            "calibration_left": r.calib.to_attrs(),
            "calibration_right": "calibration_left mirrored horizontally, gain 0.97",
        },
    }


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate (sensible at 0 and n, unlike +- 2 se)."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    d = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, centre - half), min(1.0, centre + half)


def evaluate(
    env,
    controller,
    episodes: int,
    seed: int = EVAL_SEED,
    out: str | os.PathLike | None = None,
    gifs: int = 3,
    progress: bool = True,
    label: str = "",
) -> dict[str, Any]:
    """Success rate of ``controller`` on ``env`` over seeds ``seed .. seed + episodes - 1``.

    With ``out``, writes ``out/eval.json`` and GIFs of the first ``gifs`` episodes
    (``out/rollouts/seed_<S>_<success|failure>.gif``: wrist camera | both pads).
    """
    outcomes = []
    gif_paths = []
    bar = tqdm(range(episodes), desc=f"eval {env.name} {label}".strip(), unit="episode",
               disable=not progress)  # fmt: skip
    for i in bar:
        record = out is not None and i < gifs
        outcome, frames = rollout(env, controller, seed + i, record=record)
        outcomes.append(outcome)
        if record:
            tag = "success" if outcome.success else "failure"
            path = Path(out) / "rollouts" / f"seed_{seed + i}_{tag}.gif"
            gif_paths.append(str(save_gif(frames, path, env.cfg.control_hz)))
        bar.set_postfix(success=f"{np.mean([o.success for o in outcomes]):.0%}")
    wins = sum(o.success for o in outcomes)
    lo, hi = wilson_interval(wins, episodes)
    result = {
        "task": env.name,
        "policy": label,
        "success_rate": wins / episodes,
        "successes": wins,
        "episodes": episodes,
        "seed": seed,
        "wilson95": [lo, hi],
        "mean_steps": float(np.mean([o.steps for o in outcomes])),
        "outcomes": [o.to_dict() for o in outcomes],
        "gifs": gif_paths,
    }
    if out is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "eval.json").write_text(json.dumps(result, indent=1) + "\n")
    return result
