"""Success rate of a policy on a simulated task, over fixed seeds.

    python -m experiments.eval_policy task=peg_in_hole policy=expert|expert_blind|random|RUN_DIR \\
        episodes=50 seed=1000000 out=DIR

Writes ``DIR/eval.json`` (``success_rate``, its 95 % Wilson interval, ``episodes``, ``seed``,
per-episode outcomes) and GIFs of the first ``gifs`` rollouts (wrist camera | both pads) under
``DIR/rollouts/``. ``expert``: the scripted expert on privileged state; ``expert_blind``: the
same script without the hidden condition; ``random``: the random floor; a run directory of
``experiments.train_policy``: that policy (EMA weights, newest checkpoint), in the renderer
settings of its demonstrations.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from exumi_jax.cli import hydra_entry_point
from exumi_jax.sim.tasks import TASKS, TaskConfig, make_expert, make_task
from exumi_jax.sim.tasks.demos import EVAL_SEED, evaluate
from exumi_jax.sim.tasks.rollout import RandomController

SCRIPTED = ("expert", "expert_blind", "random")


@dataclass
class EvalPolicyConfig:
    """``task``, ``policy`` (expert | expert_blind | random | RUN_DIR), ``episodes``, ``seed``
    (the first episode's; default the evaluation seeds, disjoint from the demonstrations'),
    ``out`` (empty = ``runs/eval/<task>_<policy name>``), ``gifs`` (rollouts to save), ``env``
    (the renderer for scripted policies; a policy run brings its own)."""

    task: str = "???"
    policy: str = "???"
    episodes: int = 50
    seed: int = EVAL_SEED
    out: str = ""
    gifs: int = 3
    env: TaskConfig = field(default_factory=TaskConfig)
    progress: bool = True

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {sorted(TASKS)}, got {self.task!r}")
        if self.episodes < 1 or self.gifs < 0:
            raise ValueError("episodes must be >= 1 and gifs >= 0")
        if self.policy not in SCRIPTED and not Path(self.policy).is_dir():
            raise ValueError(
                f"policy must be one of {SCRIPTED} or a train_policy run directory; "
                f"{self.policy!r} is neither"
            )
        name = self.policy if self.policy in SCRIPTED else Path(self.policy).name
        self.out = self.out or f"runs/eval/{self.task}_{name}"


def controller_for(cfg: EvalPolicyConfig):
    """``(env, controller)`` of ``cfg.policy`` on ``cfg.task``."""
    if cfg.policy in SCRIPTED:
        env = make_task(cfg.task, cfg.env)
        if cfg.policy == "random":
            return env, RandomController(env)
        return env, make_expert(env, blind=cfg.policy == "expert_blind")
    from exumi_jax.policy.runner import PolicyController
    from exumi_jax.policy.trainer import load_policy

    policy = load_policy(cfg.policy)
    if policy.task != cfg.task:
        raise ValueError(f"{cfg.policy} was trained on {policy.task!r}, not {cfg.task!r}")
    return make_task(cfg.task, policy.env), PolicyController(policy)


def run(cfg: EvalPolicyConfig) -> dict:
    env, controller = controller_for(cfg)
    result = evaluate(env, controller, cfg.episodes, cfg.seed, cfg.out, cfg.gifs, cfg.progress,
                      label=cfg.policy)  # fmt: skip
    lo, hi = result["wilson95"]
    print(
        f"{cfg.task} {cfg.policy}: success {result['successes']}/{result['episodes']} = "
        f"{result['success_rate']:.0%} (95 % CI {lo:.0%}-{hi:.0%}), seeds {cfg.seed}.."
        f"{cfg.seed + cfg.episodes - 1}"
    )
    print(f"eval.json: {cfg.out}/eval.json")
    return result


main = hydra_entry_point("eval_policy", EvalPolicyConfig, run, code=2)

if __name__ == "__main__":
    main()
