"""The pretraining config: validated dataclasses that Hydra's ``pretrain.yaml`` binds to, and the
resume keys of a pretraining run.

Every value is checked when the config is bound (``__post_init__``), before any data is made or
anything is written: a bad value is one :class:`~exumi_jax.cli.ConfigError` line naming it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import ClassVar

from exumi_jax.data.pipeline import PipelineConfig
from exumi_jax.engine.config import RunConfig, TrainerConfig, raise_problems
from exumi_jax.engine.resume import ResumeKeys
from exumi_jax.models.byol import BYOLConfig
from exumi_jax.models.tpp_config import TPPArchitecture, TPPConfig
from exumi_jax.sim.default_dataset import DataConfig

__all__ = [
    "ModelConfig",
    "AblationConfig",
    "PretrainConfig",
    "tpp_config",
    "model_pipeline",
]

METHODS = ("tpp", "byol")

# what a change of a key means when a pretraining run resumes (see engine/resume.py)
RESUME_KEYS = ResumeKeys(
    structural=("method", "model", "ablation", "byol", "trainer.train_vae"),
    # memory/compute choices and the initialisation (the restore overwrites it)
    structural_except=(
        "model.vae_weights", "model.vae.remat", "model.fusion.remat", "model.diffusion.remat",
    ),
    data=("data", "pipeline"),
)  # fmt: skip


@dataclass
class ModelConfig(TPPArchitecture):
    """``configs/model/*.yaml``: the TPP architecture (shapes, loss weights), a name, and an
    optional local VAE weights file."""

    name: str = "small"
    vae_weights: str = ""  # a local .npz of VAE parameters to start from (nothing is downloaded)

    _where: ClassVar[str] = "model."

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("model.name must not be empty")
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
class PretrainConfig(RunConfig):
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
        p += self.run_problems()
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
        raise_problems(p)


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
