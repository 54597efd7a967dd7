"""TPP pretraining.

    python -m experiments.pretrain                                   # synthetic default, model=small
    python -m experiments.pretrain model=tiny trainer.max_steps=3 +ablation=no_action run_dir=D

Re-running the same command resumes from ``run_dir``.
"""

from __future__ import annotations

import logging

import hydra
from omegaconf import DictConfig

from exumi_jax.config import register_schema, run_or_exit
from exumi_jax.training.config import PretrainConfig
from exumi_jax.training.evaluation import beats_persistence_line
from exumi_jax.training.pretrain import run

register_schema("pretrain_schema", PretrainConfig)


def pretrain(cfg: PretrainConfig) -> dict:
    result = run(cfg)
    train, ev = result["train"], result["eval"]
    print(f"step {result['step']}: train loss {train.get('train/loss', float('nan')):.4f}")
    print(beats_persistence_line(ev))
    print(f"checkpoints: {result['checkpoints']}")
    return result


@hydra.main(config_path="../configs", config_name="pretrain", version_base="1.3")
def main(cfg: DictConfig) -> None:
    for name in ("absl", "orbax", "jax", "grain"):  # keep the console to progress and results
        logging.getLogger(name).setLevel(logging.WARNING)
    run_or_exit(pretrain, cfg, PretrainConfig)


if __name__ == "__main__":
    main()
