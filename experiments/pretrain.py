"""Pretraining: TPP, or the BYOL baseline.

    python -m experiments.pretrain                                   # synthetic default, model=tiny
    python -m experiments.pretrain model=tiny trainer.max_steps=3 +ablation=no_action run_dir=D
    python -m experiments.pretrain method=byol                       # BYOL on single frames

Re-running the same command resumes from ``run_dir``.
"""

from __future__ import annotations

from exumi_jax.host_malloc import reexec_with_malloc_tunables

if __name__ == "__main__":  # first: glibc reads GLIBC_TUNABLES only at process start
    reexec_with_malloc_tunables()

# ruff: noqa: E402  (the heavy imports come after the re-exec)

from exumi_jax.cli import hydra_entry_point
from exumi_jax.training.config import PretrainConfig
from exumi_jax.training.methods import get_method
from exumi_jax.training.pretrain import run


def pretrain(cfg: PretrainConfig) -> dict:
    result = run(cfg)
    train, ev = result["train"], result["eval"]
    print(f"step {result['step']}: train loss {train.get('train/loss', float('nan')):.4f}")
    print(get_method(cfg.method).summary(ev))
    print(f"checkpoints: {result['checkpoints']}")
    return result


main = hydra_entry_point("pretrain", PretrainConfig, pretrain)

if __name__ == "__main__":
    main()
