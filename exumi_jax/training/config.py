"""The pretraining config: validated dataclasses that Hydra's ``pretrain.yaml`` binds to.

Every value is checked when the config is bound (``__post_init__``), before any data is made or
anything is written: a bad value is one :class:`~exumi_jax.cli.ConfigError` line naming it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import ClassVar

from exumi_jax.data.pipeline import PipelineConfig
from exumi_jax.models.byol import BYOLConfig
from exumi_jax.models.tpp import TPPArchitecture, TPPConfig
from exumi_jax.sim.default_dataset import DataConfig
from exumi_jax.training.state import OptimConfig

__all__ = [
    "ModelConfig",
    "AblationConfig",
    "TrainerConfig",
    "PretrainConfig",
    "tpp_config",
    "model_pipeline",
]

WANDB_MODES = ("offline", "online", "disabled")
METHODS = ("tpp", "byol")
RESUME_MODES = ("auto", "force")


def _raise(problems: list[str]) -> None:
    if problems:
        raise ValueError("; ".join(problems))


@dataclass
class ModelConfig(TPPArchitecture):
    """``configs/model/*.yaml``: the TPP architecture (shapes, loss weights), a name, and an
    optional local VAE weights file."""

    name: str = "small"
    vae_weights: str = ""  # a local .npz of VAE parameters to start from (nothing is downloaded)

    def __post_init__(self) -> None:
        p = []
        v, f, d = self.vae, self.fusion, self.diffusion
        if not self.name:
            p.append("model.name must not be empty")
        if self.resolution < 1 or self.rgb_resolution < 0:
            p.append(
                f"model.resolution must be >= 1 and model.rgb_resolution >= 0, got {self.resolution} and "
                f"{self.rgb_resolution}"
            )
        if not v.channel_mult or min(v.channel_mult) < 1:
            p.append(
                f"model.vae.channel_mult must be a non-empty list of ints >= 1, got {v.channel_mult}"
            )
        for key, val in (
            ("vae.base_channels", v.base_channels),
            ("vae.latent_channels", v.latent_channels),
            ("vae.blocks", v.blocks),
            ("fusion.width", f.width),
            ("fusion.depth", f.depth),
            ("fusion.decoder_depth", f.decoder_depth),
            ("fusion.heads", f.heads),
            ("fusion.patch_size", f.patch_size),
            ("fusion.max_offset", f.max_offset),
            ("diffusion.width", d.width),
            ("diffusion.depth", d.depth),
            ("diffusion.train_steps", d.train_steps),
            ("rgb_width", self.rgb_width),
        ):
            if val < 1:
                p.append(f"model.{key} must be >= 1, got {val}")
        if f.heads >= 1 and f.width % f.heads:
            p.append(
                f"model.fusion.width {f.width} must be divisible by model.fusion.heads {f.heads}"
            )
        if not 0.0 <= f.max_mask_ratio <= 1.0:
            p.append(f"model.fusion.max_mask_ratio must be in [0, 1], got {f.max_mask_ratio}")
        if not 1 <= d.sample_steps <= max(d.train_steps, 1):
            p.append(
                f"model.diffusion.sample_steps must be in [1, train_steps = {d.train_steps}], "
                f"got {d.sample_steps}"
            )
        for key in ("diffusion_weight", "recon_weight", "vae_recon_weight", "kl_weight"):
            if getattr(self, key) < 0:
                p.append(f"model.{key} must be >= 0, got {getattr(self, key)}")
        if self.x0_clip <= 0:
            p.append(f"model.x0_clip must be > 0, got {self.x0_clip}")
        for key in ("vae_recon_frames", "recon_frames"):
            if not 0 <= getattr(self, key) <= 4:
                p.append(f"model.{key} must be in [0, 4] (0 = all 4), got {getattr(self, key)}")
        _raise(p)
        super().__post_init__()


@dataclass
class AblationConfig:
    name: str = "full"
    use_history: bool = True
    use_action: bool = True
    use_rgb: bool = True

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("ablation.name must not be empty")


@dataclass
class TrainerConfig(OptimConfig):
    """``configs/trainer/*.yaml``: the optimizer's settings (:class:`OptimConfig`, whose
    defaults these are: ``lr``, ``warmup_steps``, ``max_steps``, ``weight_decay``, ``grad_clip``,
    ``train_vae``, ``adam_mu_dtype``) and the loop's."""

    _where: ClassVar[str] = "trainer."

    seed: int = 0
    batch_size: int = 16
    eval_every: int = 500
    checkpoint_every: int = 250
    log_every: int = 10
    ema_decay: float = 0.995
    compute_dtype: str = "float32"
    num_workers: int = 0
    num_devices: int = 0  # 0 = all local devices
    eval_batches: int = 0  # 0 = the whole fixed validation set
    # DDIM steps of the point prediction that val/mse scores; 1 = the v head's estimate of the
    # conditional mean (see training/evaluation.py); an eps head needs more (it cannot
    # estimate x0 at the highest noise level)
    eval_point_steps: int = 1
    eval_sample_steps: int = 10  # DDIM steps of the one random sample (val/mse_sample)
    keep_checkpoints: int = 3

    def optim(self) -> OptimConfig:
        """The optimizer's part, as its own config."""
        return OptimConfig(**{f.name: getattr(self, f.name) for f in fields(OptimConfig)})

    def __post_init__(self) -> None:
        p = []
        try:
            super().__post_init__()
        except ValueError as err:
            p.append(str(err))
        if self.compute_dtype not in ("float32", "bfloat16"):
            p.append(
                f"trainer.compute_dtype must be float32 or bfloat16, got {self.compute_dtype!r}"
            )
        for key, low in (
            ("seed", 0),
            ("batch_size", 1),
            ("eval_every", 1),
            ("checkpoint_every", 1),
            ("log_every", 1),
            ("num_workers", 0),
            ("num_devices", 0),
            ("eval_batches", 0),
            ("eval_point_steps", 1),
            ("eval_sample_steps", 1),
            ("keep_checkpoints", 1),
        ):
            if getattr(self, key) < low:
                p.append(f"trainer.{key} must be >= {low}, got {getattr(self, key)}")
        if not 0.0 <= self.ema_decay < 1.0:
            p.append(f"trainer.ema_decay must be in [0, 1), got {self.ema_decay}")
        _raise(p)


@dataclass
class PretrainConfig:
    """``configs/pretrain.yaml``. ``method``: ``tpp`` (the model of ``model.*`` and
    ``ablation.*``) or ``byol`` (the single-frame baseline of ``byol.*``; it takes only the
    tactile resolution from ``model.*``, and no ablation)."""

    method: str = "tpp"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    ablation: AblationConfig = field(default_factory=AblationConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    byol: BYOLConfig = field(default_factory=BYOLConfig)
    run_dir: str = "runs/pretrain"
    wandb: str = "offline"  # offline | online | disabled
    distributed: bool = False  # call jax.distributed.initialize() (multi-host)
    # auto: resume from run_dir's checkpoints when the config fits (model and ablation must be
    # the same; data, pipeline, trainer.seed and trainer.batch_size too unless "force")
    resume: str = "auto"

    def __post_init__(self) -> None:
        p = []
        if self.method not in METHODS:
            p.append(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        a = self.ablation
        if self.method == "byol" and not (a.use_history and a.use_action and a.use_rgb):
            p.append(
                f"method=byol sees single tactile frames only: ablation {a.name!r} switches off "
                "inputs it never uses; leave ablation at full"
            )
        if self.wandb not in WANDB_MODES:
            p.append(f"wandb must be offline, online or disabled, got {self.wandb!r}")
        if self.resume not in RESUME_MODES:
            p.append(f"resume must be auto or force, got {self.resume!r}")
        if not self.run_dir:
            p.append("run_dir must not be empty")
        pl = self.pipeline
        for key, model_side in (
            ("resolution", self.model.resolution),
            ("rgb_resolution", self.model.rgb_resolution),
        ):
            if getattr(pl, key) not in (0, model_side):
                p.append(
                    f"pipeline.{key} is taken from model.{key} ({model_side}): leave it unset, "
                    f"got {getattr(pl, key)}"
                )
        if pl.jitter < 0 or pl.samples_per_epoch < 0 or pl.pixel_threshold < 0:
            p.append(
                "pipeline.jitter, pipeline.samples_per_epoch and pipeline.pixel_threshold must "
                f"be >= 0, got {pl.jitter}, {pl.samples_per_epoch} and {pl.pixel_threshold}"
            )
        if not 0.0 <= pl.share_threshold <= 1.0:
            p.append(f"pipeline.share_threshold must be in [0, 1], got {pl.share_threshold}")
        tpp = self.method == "tpp"
        if tpp and self.model.diffusion.prediction == "eps" and self.trainer.eval_point_steps == 1:
            p.append(
                "trainer.eval_point_steps=1 takes the head's x0 estimate at the highest noise "
                "level, which an eps head (model.diffusion.prediction=eps) cannot give: set "
                "trainer.eval_point_steps to 10 or use prediction v"
            )
        if self.model.vae_warmup_steps > 0 and not self.trainer.train_vae:
            p.append(
                f"model.vae_warmup_steps={self.model.vae_warmup_steps} trains only the VAE, "
                "but trainer.train_vae is false: set one of them off"
            )
        _raise(p)


def model_pipeline(cfg: PretrainConfig) -> PipelineConfig:
    """``cfg.pipeline`` with the image sides the model takes (``model.resolution``,
    ``model.rgb_resolution``): the chunks a run of ``cfg`` trains and is evaluated on."""
    m = cfg.model
    return replace(cfg.pipeline, resolution=m.resolution, rgb_resolution=m.rgb_resolution)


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
