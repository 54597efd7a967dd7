"""The pretraining config: validated dataclasses that Hydra's ``pretrain.yaml`` binds to."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

from exumi_jax.data.default_dataset import DataConfig
from exumi_jax.data.pipeline import PipelineConfig
from exumi_jax.models.tpp import TPPArchitecture, TPPConfig
from exumi_jax.training.state import OptimConfig

__all__ = ["ModelConfig", "AblationConfig", "TrainerConfig", "PretrainConfig", "tpp_config"]


@dataclass
class ModelConfig(TPPArchitecture):
    """``configs/model/*.yaml``: the TPP architecture (shapes, loss weights), a name, and an
    optional local VAE weights file."""

    name: str = "small"
    vae_weights: str = ""  # a local .npz of VAE parameters to start from (nothing is downloaded)


@dataclass
class AblationConfig:
    name: str = "full"
    use_history: bool = True
    use_action: bool = True
    use_rgb: bool = True


@dataclass
class TrainerConfig:
    seed: int = 0
    max_steps: int = 100
    batch_size: int = 8
    eval_every: int = 50
    checkpoint_every: int = 50
    log_every: int = 10
    lr: float = 3e-4
    warmup_steps: int = 50
    weight_decay: float = 0.05
    grad_clip: float = 1.0
    ema_decay: float = 0.995
    train_vae: bool = True
    compute_dtype: str = "float32"
    adam_mu_dtype: str = "float32"  # "bfloat16": Adam's first moment in bf16 (-2 bytes/param)
    num_workers: int = 0
    num_devices: int = 0  # 0 = all local devices
    eval_batches: int = 2
    eval_sample_steps: int = 10
    keep_checkpoints: int = 3

    def optim(self) -> OptimConfig:
        return OptimConfig(
            lr=self.lr,
            warmup_steps=self.warmup_steps,
            max_steps=self.max_steps,
            weight_decay=self.weight_decay,
            grad_clip=self.grad_clip,
            train_vae=self.train_vae,
            mu_dtype=self.adam_mu_dtype,
        )

    def __post_init__(self) -> None:
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(
                f"compute_dtype must be float32 or bfloat16, got {self.compute_dtype!r}"
            )
        if self.adam_mu_dtype not in ("float32", "bfloat16"):
            raise ValueError(
                f"adam_mu_dtype must be float32 or bfloat16, got {self.adam_mu_dtype!r}"
            )
        if self.max_steps < 0 or self.batch_size < 1:
            raise ValueError("max_steps must be >= 0 and batch_size >= 1")
        if min(self.eval_every, self.checkpoint_every, self.log_every) < 1:
            raise ValueError("eval_every, checkpoint_every and log_every must be >= 1")


@dataclass
class PretrainConfig:
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    ablation: AblationConfig = field(default_factory=AblationConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    run_dir: str = "runs/pretrain"
    wandb: str = "offline"
    distributed: bool = False  # call jax.distributed.initialize() (multi-host)


def tpp_config(cfg: PretrainConfig) -> TPPConfig:
    m, a = cfg.model, cfg.ablation
    return TPPConfig(
        **{f.name: getattr(m, f.name) for f in fields(TPPArchitecture)},
        num_actions=cfg.pipeline.num_actions,
        use_history=a.use_history,
        use_action=a.use_action,
        use_rgb=a.use_rgb,
        train_vae=cfg.trainer.train_vae,
    )
