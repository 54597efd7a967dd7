"""Diffusion-policy training on a task's demonstrations or on a recorded dataset, through the
one training loop.

    run(PolicyTrainConfig(task="peg_in_hole", tactile="tpp", encoder_checkpoint=RUN_DIR))
    run(PolicyTrainConfig(dataset="data/session.zarr", tactile="direct"))

``tactile``: ``none`` (vision + proprioception), ``direct`` (a tactile CNN trained end to end),
``tpp`` / ``byol`` (the frozen encoder of a pretraining run, ``encoder_checkpoint``, through
:func:`~exumi_jax.pretraining.model.load_run` and its ``encode_tactile(features=
policy.tactile.features)``; its parameters are outside the optimizer; a feature map is read by a
trained ``policy.tactile.readout``). A frozen query reads only what pretraining trained: the
fusion features of a model that conditions on actions or RGB read its null embeddings, and are
refused when the run never trained them (``model.condition_dropout=0``).

The data: a simulated task's demonstrations (``demos``; empty = ``data/demos_<task>.zarr``;
the entry point collects them with the scripted expert when missing) fix the renderer's
resolutions, and so the policy's image size; an encoder of another tactile resolution is
refused. A dataset of the store's schema (``dataset``: ours or UMI's / exUMI's, opened by
:mod:`exumi_jax.data.policy_dataset`) is resized to the policy's sides (``policy.image_size``;
touch to the frozen encoder's resolution or ``policy_data.tactile_resolution``); it has no
simulator, so only the validation metrics below evaluate its policy. The samples' latencies
(``policy_data.latency``, resolved from the dataset) are saved resolved in the run's config.

Every checkpoint records the config, the demonstration store, the action and proprioception
statistics, the task's environment config (for a recorded dataset: the policy's input sides and
the frame rate as ``control_hz``), the encoder's own pretraining config (so
:func:`load_policy` rebuilds the model without the encoder's run dir), the resizing of each
image key (``inputs``) and the sample timing (``timing``: fps, latencies in frames). Eval rows:
``val/loss`` (the DDPM loss on the validation episodes, fixed keys), ``val/action_mse`` (DDIM
chunks vs the demonstrated ones, normalized units) beside ``val/action_mse_mean_chunk`` (the
train split's mean chunk: the no-learning baseline).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from exumi_jax.batch import ACTION
from exumi_jax.cli import to_dataclass
from exumi_jax.data.policy_dataset import Inputs, frame_rate
from exumi_jax.data.policy_samples import PolicySource
from exumi_jax.data.stats import ActionNormalizer
from exumi_jax.data.store import open_dataset
from exumi_jax.engine import loop
from exumi_jax.engine.config import TrainerConfig
from exumi_jax.engine.distributed import (
    host_value,
    local_rows,
    process_batch_size,
    sum_over_processes,
)
from exumi_jax.engine.step import ModelBinder
from exumi_jax.models.layers import check_features
from exumi_jax.models.policy import DiffusionPolicy, PolicyConfig, upgrade_policy_meta
from exumi_jax.policy.config import RESUME_KEYS, PolicyTrainConfig
from exumi_jax.pretraining.config import PretrainConfig
from exumi_jax.pretraining.model import (
    build_model,
    checkpoint_step,
    load_run,
    restore_ema,
    run_meta,
)
from exumi_jax.sim.tasks import TaskConfig

__all__ = ["run", "load_policy", "LoadedPolicy"]


# ------------------------------------------------------------------------------ the model
def encoder_frame_step(run_dir: str, cfg: PretrainConfig, control_hz: float) -> int:
    """How many frames of the encoder's pretraining data lie between two policy steps at
    ``control_hz``: the spacing at which the policy's tactile history must be offered to it
    (``policy.tactile.frame_step``). Runs that did not record their data's frame rate are taken
    to have been trained at the policy's rate per tactile step (``pipeline.tactile_stride``)."""
    fps = run_meta(run_dir).get("frame_rate")
    if not fps:
        return cfg.pipeline.tactile_stride
    return max(1, round(fps / control_hz))


def _encoder(
    run_dir: str, method: str, resolution: int | None, control_hz: float,
    random_init: int | None = None,
) -> tuple[nnx.Module, dict, int, int]:  # fmt: skip
    """``(frozen encoder, its pretraining config, its checkpoint step, its frame step)`` of a
    pretraining run (the frame step: :func:`encoder_frame_step`; 0 for BYOL, which reads
    single frames). ``resolution``: the data's tactile side, which must be the encoder's (None:
    the data is resized to it). ``random_init``: a seed: the run's architecture freshly
    initialised from it (the random-init control; checkpoint step 0)."""
    model, _, cfg = load_run(run_dir)
    if random_init is not None:
        cfg = replace(cfg, trainer=replace(cfg.trainer, seed=random_init))
        model = build_model(cfg, vae_weights=False)
    if cfg.method != method:
        raise ValueError(f"tactile={method} but {run_dir} is a method={cfg.method} run")
    if resolution is not None and cfg.model.resolution != resolution:
        raise ValueError(
            f"{run_dir} encodes {cfg.model.resolution} px tactile frames, the demonstrations "
            f"have {resolution} px: collect them with env.tactile_resolution={cfg.model.resolution}"
        )
    step = encoder_frame_step(run_dir, cfg, control_hz) if method == "tpp" else 0
    ckpt_step = 0 if random_init is not None else checkpoint_step(run_dir)
    return model, loop.jsonable(asdict(cfg)), ckpt_step, step


def frozen_features(encoder: nnx.Module, features: str, run_dir: str, trained: bool) -> str:
    """The features a policy reads from ``encoder`` (``""`` = its spatial default), refused
    when they would read null embeddings pretraining never trained (``trained``: the encoder
    holds a run's trained weights, not the random-init control's)."""
    features = features or type(encoder).FEATURES[0]
    check_features(encoder, features)
    untrained = getattr(encoder, "untrained_conditions", lambda: ())()
    if trained and features in ("fusion_tokens", "pooled") and untrained:
        raise ValueError(
            f"{run_dir}: policy.tactile.features={features} reads {' and '.join(untrained)}, "
            "which this run never trained (model.condition_dropout=0 in a model that "
            "conditions on actions / RGB): pretrain with model.condition_dropout > 0, or read "
            "policy.tactile.features=vae_latent"
        )
    return features


def feature_shape(encoder: nnx.Module, features: str, resolution: int) -> list[int]:
    """The shape of ``encoder.encode_tactile(features=features)`` per history: [D] or [h, w, C]."""
    x = jax.ShapeDtypeStruct((1, 4, resolution, resolution, 3), jnp.float32)
    out = jax.eval_shape(lambda h: encoder.encode_tactile(h, features=features), x)
    return [int(d) for d in out.shape[1:]]


def policy_config(
    cfg: PolicyTrainConfig, image_size: int, shape: list[int] | None = None,
    frame_step: int = 0, features: str = "",
) -> PolicyConfig:  # fmt: skip
    mode = {"none": "none", "direct": "direct"}.get(cfg.tactile, "frozen")
    frozen = mode == "frozen"
    tactile = replace(cfg.policy.tactile, mode=mode, shape=list(shape or []) if frozen else [],
                      frame_step=frame_step, features=features if frozen else "")  # fmt: skip
    return replace(cfg.policy, image_size=image_size, tactile=tactile)


def build_policy(pcfg: PolicyConfig, encoder: nnx.Module | None, seed: int) -> DiffusionPolicy:
    return DiffusionPolicy(pcfg, encoder, rngs=nnx.Rngs(seed))


# ------------------------------------------------------------------------------ evaluation
def _evaluator(bind: ModelBinder, mean_chunk: np.ndarray):
    @jax.jit
    def stats(params, batch, key):
        model = bind(params)
        k1, k2 = jax.random.split(key)
        loss, _ = model.loss(batch, k1)
        pred = model.predict_action(batch, k2, temperature=0.0)
        err = jnp.mean(jnp.square(pred - batch[ACTION]), axis=(1, 2))
        base = jnp.mean(jnp.square(mean_chunk[None] - batch[ACTION]), axis=(1, 2))
        return loss, err, base

    def evaluate(params, batches, key, max_batches):
        # sums over this process's valid rows, added up over the processes
        tot = {"val/loss": 0.0, "val/action_mse": 0.0, "val/action_mse_mean_chunk": 0.0}
        n = 0.0
        for b, (host, batch) in enumerate(batches):
            if max_batches is not None and b >= max_batches:
                break
            loss, err, base = stats(params, batch, jax.random.fold_in(key, b))
            valid = np.asarray(host["valid"], bool)
            tot["val/loss"] += float(host_value(loss)) * valid.sum()
            tot["val/action_mse"] += float(local_rows(err)[valid].sum())
            tot["val/action_mse_mean_chunk"] += float(local_rows(base)[valid].sum())
            n += int(valid.sum())
        if jax.process_count() > 1:
            tot, n = sum_over_processes((tot, n))
        return {k: float(v) / max(float(n), 1.0) for k, v in tot.items()}, None

    return evaluate


# ------------------------------------------------------------------------------ the data
@dataclass
class _Frozen:
    """A frozen encoder, what the policy reads of it and at what tactile side (px)."""

    encoder: nnx.Module
    config: dict
    step: int
    frame_step: int
    features: str
    shape: list[int]
    resolution: int


def _frozen(cfg: PolicyTrainConfig, resolution: int | None, control_hz: float) -> _Frozen | None:
    """The frozen encoder of ``tactile=tpp|byol`` (None for the others); ``resolution``: the
    data's tactile side it must encode (None: the data is resized to the encoder's)."""
    if cfg.tactile not in ("tpp", "byol"):
        return None
    random_init = cfg.trainer.seed if cfg.encoder_random_init else None
    encoder, encoder_cfg, step, frame_step = _encoder(
        cfg.encoder_checkpoint, cfg.tactile, resolution, control_hz, random_init
    )
    res = int(encoder_cfg["model"]["resolution"])
    features = frozen_features(encoder, cfg.policy.tactile.features, cfg.encoder_checkpoint,
                               trained=random_init is None)  # fmt: skip
    shape = feature_shape(encoder, features, res)
    init = "a random init of " if random_init is not None else ""
    print(f"frozen {cfg.tactile} encoder ({init}{cfg.encoder_checkpoint}): {features} "
          f"{shape} per history, read by {cfg.policy.tactile.readout if len(shape) == 3 else 'none'}")  # fmt: skip
    if frame_step:
        print(f"the frozen TPP encoder reads the tactile history at offsets "
              f"{[frame_step * k for k in range(-3, 1)]} of its frames")  # fmt: skip
    return _Frozen(encoder, encoder_cfg, step, frame_step, features, shape, res)


@dataclass
class _Data:
    """What a run trains on: the dataset, its samples, the environment config the run records
    (the simulator's, or for a recorded dataset the policy's input sides and frame rate), the
    frozen encoder and the policy's image side."""

    path: Path
    source: PolicySource
    env: TaskConfig
    frozen: _Frozen | None
    image_size: int


def _demos(cfg: PolicyTrainConfig) -> Path:
    path = Path(cfg.demos)
    if not path.exists():  # the trainer makes no data: the entry point collects it
        raise FileNotFoundError(
            f"demos {path} not found: collect them with python -m experiments.collect_demos "
            f"task={cfg.task} out={path}"
        )
    return path.resolve()


def _from_demos(cfg: PolicyTrainConfig) -> _Data:
    """A simulated task's demonstrations: the renderer's sides are the policy's."""
    demos = _demos(cfg)
    source = PolicySource(demos, cfg.policy_data, cfg.trainer.seed, max_episodes=cfg.max_demos)
    attrs = source.attrs
    if attrs.get("task") != cfg.task:
        raise ValueError(f"{demos} holds demonstrations of {attrs.get('task')!r}, not {cfg.task!r}")
    env_cfg = TaskConfig.from_record(attrs["task_config"], f"demos {demos}")
    frozen = _frozen(cfg, env_cfg.tactile_resolution, env_cfg.control_hz)
    return _Data(demos, source, env_cfg, frozen, env_cfg.rgb_resolution)


def _from_dataset(cfg: PolicyTrainConfig) -> _Data:
    """Any dataset of the store's schema, its images resized to the model's sides."""
    path = Path(cfg.dataset)
    if not path.exists():
        raise FileNotFoundError(f"dataset {path} not found")
    if cfg.env != TaskConfig():
        raise ValueError(
            "env.* sets the simulator's renderer, which a dataset= run does not use: the "
            "policy's sides are policy.image_size and policy_data.tactile_resolution"
        )
    path = path.resolve()
    with open_dataset(path) as store:
        fps, _ = frame_rate(store)
    if not 1 <= fps <= 100:  # TaskConfig.control_hz: one action per frame
        raise ValueError(f"{path}: {fps:g} fps; the policy acts once per frame, at 1-100 Hz")
    frozen = _frozen(cfg, None, fps)
    inputs = Inputs(
        tactile=cfg.tactile != "none", rgb_size=cfg.policy.image_size,
        tactile_size=frozen.resolution if frozen else cfg.policy_data.tactile_resolution,
        channel_order=True,
    )  # fmt: skip
    source = PolicySource(path, cfg.policy_data, cfg.trainer.seed, cfg.max_demos, inputs)
    default = TaskConfig()
    env_cfg = replace(default, rgb_resolution=cfg.policy.image_size, control_hz=fps,
                      tactile_resolution=source.tactile_side or default.tactile_resolution)  # fmt: skip
    print(f"{path}: a recorded dataset, no simulator to evaluate in: the closed-loop "
          "evaluation is skipped (the val loss and action MSE of its validation episodes are "
          "kept)")  # fmt: skip
    return _Data(path, source, env_cfg, frozen, cfg.policy.image_size)


def _describe(source: PolicySource) -> str:
    """One line: the frame rate, the observation spacing, the latencies and the resizing."""

    def ms(lat) -> str:
        return ", ".join(f"{k} {getattr(lat, k + '_s') * 1e3:g} ms"
                         for k in ("camera", "tactile", "robot", "gripper", "action"))  # fmt: skip

    sizes = "; ".join(
        f"{k} {r['from'][0]}x{r['from'][1]} -> {r['to'][0]}x{r['to'][1]} ({r['interpolation']})"
        for k, r in source.resize.items()
    )
    return (f"{source.fps:g} fps ({source.fps_source}); observations every "
            f"{source.timing.down} frame(s); sample shifts {ms(source.cfg.shift)}; deployment "
            f"latency {ms(source.latency)} ({source.latency_source}); {sizes}")  # fmt: skip


# ------------------------------------------------------------------------------ the job
def run(
    cfg: PolicyTrainConfig, progress: bool = True, stop_at: int | None = None,
    return_state: bool = False,
) -> dict[str, Any]:  # fmt: skip
    """Train (or resume) a policy; see :func:`exumi_jax.engine.loop.train`."""
    data = _from_dataset(cfg) if cfg.dataset else _from_demos(cfg)
    source, env_cfg, frozen = data.source, data.env, data.frozen
    # the config the run records: the resolved latencies (the deployment reads them there)
    # and, for a recorded dataset, the environment config of its inputs
    saved = replace(cfg, policy_data=source.cfg, env=env_cfg if cfg.dataset else cfg.env)
    if frozen is None:
        pcfg = policy_config(cfg, data.image_size)
    else:
        pcfg = policy_config(cfg, data.image_size, frozen.shape, frozen.frame_step,
                             frozen.features)  # fmt: skip
    info = source.info("train")
    print(
        f"{data.path}: {info['episodes']} train / {len(source.splits['val'])} val episodes, "
        f"{info['samples_per_epoch']} train steps ({info['width_change_samples']} change the "
        f"width, drawn {cfg.policy_data.width_change_weight:g}x as often); tactile={cfg.tactile}"
    )
    print(f"{data.path}: {_describe(source)}")

    def make_data(n_dev: int) -> loop.Data:
        tr = cfg.trainer
        val = None
        if source.has_split("val"):
            val_bs = -(-min(tr.batch_size, 64) // n_dev) * n_dev  # global
            val = source.loader("val", process_batch_size(val_bs))
        return loop.Data(
            path=str(data.path),
            # trainer.batch_size is the global batch: each process loads its share
            loader=source.loader("train", process_batch_size(tr.batch_size), tr.num_workers),
            val_loader=val,
            meta={
                "action_stats": info["action_stats"],
                "proprio_stats": info["proprio_stats"],
                "policy": asdict(pcfg),
                "env": asdict(env_cfg),
                "encoder": {
                    "config": frozen.config if frozen else None,
                    "run_dir": cfg.encoder_checkpoint,
                    "step": frozen.step if frozen else None,
                },
                # what loading did to each image key (from -> to px, interpolation)
                "inputs": source.resize,
                "timing": {
                    "fps": source.fps,
                    "fps_source": source.fps_source,
                    "latency_source": source.latency_source,
                    "frames": asdict(source.timing),
                },
            },  # fmt: skip
            out={"train_episodes": info["episodes"]},
        )

    job = loop.Job(
        label=f"policy {cfg.task} {cfg.tactile}",
        run_dir=Path(cfg.run_dir),
        trainer=cfg.trainer,
        config=loop.jsonable(asdict(saved)),
        resume=cfg.resume,
        wandb=cfg.wandb,
        make_data=make_data,
        make_model=lambda: build_policy(pcfg, frozen.encoder if frozen else None, cfg.trainer.seed),
        make_evaluator=lambda bind: _evaluator(bind, jnp.asarray(source.mean_chunk)),
        resume_keys=RESUME_KEYS,
        distributed=cfg.distributed,
        best_metric="val/action_mse",  # the checkpoint load_policy(which="best") gives
    )
    return loop.train(job, progress, stop_at, return_state)


# ------------------------------------------------------------------------------ loading
@dataclass
class LoadedPolicy:
    """A trained policy: the model (EMA weights), its statistics and the task it was trained
    on, with the environment config of its demonstrations."""

    model: DiffusionPolicy
    action_stats: ActionNormalizer
    proprio_stats: ActionNormalizer
    task: str
    env: TaskConfig
    config: dict
    step: int


def load_policy(run_dir: str | Path, step: int | None = None, which: str = "last") -> LoadedPolicy:
    """The policy of a ``train_policy`` run at ``step``, else at ``which``: ``"last"`` (its
    newest checkpoint) or ``"best"`` (the kept one with the lowest ``val/action_mse``)."""

    def build(meta: dict):
        if "proprio_stats" not in meta:
            raise ValueError(f"{run_dir} is not a policy run (no proprio statistics)")
        pcfg = to_dataclass(upgrade_policy_meta(meta["policy"]), PolicyConfig)
        encoder = None
        if pcfg.tactile.mode == "frozen":  # its structure; the weights come with the policy's
            encoder = build_model(to_dataclass(meta["encoder"]["config"], PretrainConfig),
                                  vae_weights=False)  # fmt: skip
        trainer = to_dataclass(meta["config"]["trainer"], TrainerConfig)
        return build_policy(pcfg, encoder, 0), trainer.optim()

    model, meta, step = restore_ema(run_dir, step, build, which)
    return LoadedPolicy(
        model=model,
        action_stats=ActionNormalizer.from_dict(meta["action_stats"]),
        proprio_stats=ActionNormalizer.from_dict(meta["proprio_stats"]),
        task=meta["config"]["task"],
        env=TaskConfig.from_record(meta["env"], f"policy run {run_dir}"),
        config=json.loads(json.dumps(meta["config"])),
        step=step,
    )
