"""Train a diffusion policy on a simulated task's demonstrations.

    python -m experiments.train_policy task=peg_in_hole tactile=none|direct|byol|tpp \\
        [encoder_checkpoint=RUN_DIR] [run_dir=D] [trainer.max_steps=N] [max_demos=30]

Missing demonstrations (``demos=``, default ``data/demos_<task>.zarr``) are collected first.
Re-running the same command resumes from ``run_dir``. See exumi_jax/policy/trainer.py.
"""

from __future__ import annotations

from pathlib import Path

from exumi_jax.cli import hydra_entry_point
from exumi_jax.policy.config import PolicyTrainConfig
from exumi_jax.policy.trainer import run
from exumi_jax.sim.tasks.demos import collect_demos


def train_policy(cfg: PolicyTrainConfig) -> dict:
    demos = Path(cfg.demos)
    if not demos.exists():  # the data first
        print(f"{demos} not found: collecting {cfg.demos_episodes} expert demonstrations")
        collect_demos(cfg.task, demos, cfg.demos_episodes, 0, cfg.env)
    result = run(cfg)
    train, ev = result["train"], result["eval"]
    print(f"step {result['step']}: train loss {train.get('train/loss', float('nan')):.4f}")
    if ev:
        print(
            f"val loss {ev['val/loss']:.4f}; val action MSE {ev['val/action_mse']:.4f} "
            f"(the mean chunk: {ev['val/action_mse_mean_chunk']:.4f})"
        )
    print(f"checkpoints: {result['checkpoints']}")
    print(f"evaluate: python -m experiments.eval_policy task={cfg.task} policy={cfg.run_dir}")
    return result


main = hydra_entry_point("train_policy", PolicyTrainConfig, train_policy)

if __name__ == "__main__":
    main()
