"""The pretraining loop (TPP, or the BYOL baseline with ``method=byol``), in labelled sections
(big_vision style); what differs between the methods is in ``methods.py``.

``run(cfg)`` trains from scratch or resumes from ``cfg.run_dir`` (model, optimizer, EMA, step,
RNG and the data iterator are all restored, so a resumed run continues exactly). It writes
``metrics.jsonl`` (train rows: ``train/*``, ``lr``, ``grad_norm``, ``samples_per_s``,
``data_wait_s``; eval rows: ``val/mse`` beside ``val/mse_persistence``, ``val/mse_mean_frame``,
``val/mse_shuffled_actions`` and ``val/mse_per_step``, see ``evaluation.py``; BYOL:
``val/byol_loss``, ``val/feature_std``, see ``methods.py``), eval panels under
``panels/`` and checkpoints under ``checkpoints/``.

One run owns ``run_dir`` (see ``run_dir.py``): ``run_dir/.lock`` is taken before anything there
is written and released at the end, also on errors. A resume first checks that the saved config
fits the new one (``resume=force`` for other data); a checkpoint that does not restore is
reported and set aside, and the one before it used. On resume from step S the rows after S in
``metrics.jsonl`` are dropped (the run logs them again); a fresh start keeps an old
``metrics.jsonl`` as ``metrics.<time>.jsonl``.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx
from tqdm import tqdm

from exumi_jax.batch import TPP_KEYS
from exumi_jax.data.pipeline import ChunkSource
from exumi_jax.sim.default_dataset import resolve_dataset
from exumi_jax.training.checkpoint import Checkpointer
from exumi_jax.training.config import PretrainConfig, model_pipeline
from exumi_jax.training.logger import MetricsLogger, save_panel
from exumi_jax.training.memory import release_host_memory
from exumi_jax.training.methods import get_method
from exumi_jax.training.model import build_model, frozen
from exumi_jax.training.run_dir import RunDirLock, check_resume, set_aside_metrics, trim_metrics
from exumi_jax.training.state import init_state, lr_schedule, make_optimizer
from exumi_jax.training.step import (
    ModelBinder,
    make_mesh,
    make_train_step,
    replicate,
    shard_batch,
)

__all__ = ["run", "evaluate"]

log = logging.getLogger(__name__)


def evaluate(
    evaluator, params, loader, mesh, key, max_batches: int, keys=TPP_KEYS
) -> tuple[dict[str, Any], tuple | None]:
    """One eval of the method's ``evaluator`` (:mod:`exumi_jax.training.methods`) over the
    validation loader; ``max_batches`` 0 = the whole validation set. The val loader yields the
    same fixed chunks in the same order on every call."""
    it = iter(loader)
    try:
        pairs = ((host, shard_batch(host, mesh, keys)) for host in it)
        return evaluator(params, pairs, key, max_batches or None)
    finally:
        if hasattr(it, "close"):
            it.close()


def run(
    cfg: PretrainConfig,
    progress: bool = True,
    stop_at: int | None = None,
    return_state: bool = False,
) -> dict[str, Any]:
    """Train (or resume) the model of ``cfg.method``; returns the last train and eval metrics
    and the checkpoint dir (and, with ``return_state``, the final train state under
    ``"state"``).

    ``stop_at`` ends this invocation early at that step (with a checkpoint), as a preemption
    would; the schedule still targets ``trainer.max_steps``. Raises
    :class:`~exumi_jax.training.run_dir.RunDirLocked` when another run holds ``run_dir``,
    :class:`~exumi_jax.training.run_dir.ResumeMismatch` when the config does not fit the run
    being resumed and :class:`~exumi_jax.training.run_dir.NoUsableCheckpoint` when no
    checkpoint restores.
    """
    if cfg.model.vae_weights and not Path(cfg.model.vae_weights).exists():
        raise FileNotFoundError(
            f"model.vae_weights {cfg.model.vae_weights} not found (weights are never downloaded)"
        )
    if cfg.distributed:
        jax.distributed.initialize()
    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = RunDirLock(run_dir)
    if jax.process_index() == 0:  # one lock per run, held by its first process
        lock.acquire()  # before anything in run_dir is written or deleted
    try:
        ckpt = Checkpointer(run_dir, cfg.trainer.keep_checkpoints)
        try:
            return _train(cfg, run_dir, ckpt, progress, stop_at, return_state)
        finally:
            ckpt.close()
    finally:
        lock.release()


def _saved_config(ckpt: Checkpointer, run_dir: Path) -> tuple[int | None, dict, str | None]:
    """``(step, config, data_path)`` of the run being resumed: the newest readable checkpoint
    meta, else ``config.json``."""
    found = ckpt.latest_meta()
    if found is not None and "config" in found[1]:
        step, meta = found
        return step, meta["config"], meta.get("data_path")
    path = run_dir / "config.json"
    config = json.loads(path.read_text()) if path.exists() else {}
    return ckpt.latest_step(), config, None


def _train(
    cfg: PretrainConfig,
    run_dir: Path,
    ckpt: Checkpointer,
    progress: bool,
    stop_at: int | None,
    return_state: bool = False,
) -> dict[str, Any]:
    tr = cfg.trainer
    primary = jax.process_index() == 0
    mesh = make_mesh(tr.num_devices or None)
    n_dev = mesh.devices.size
    if tr.batch_size % n_dev:
        raise ValueError(f"trainer.batch_size {tr.batch_size} must be divisible by {n_dev} devices")
    config = _jsonable(asdict(cfg))
    force = cfg.resume == "force"
    # model, ablation and data settings are checked before any data is made
    saved = _saved_config(ckpt, run_dir) if ckpt.all_steps() else None
    if saved is not None and (note := check_resume(run_dir, saved[0], saved[1], config, force)):
        print(note)

    # ---------------------------------------------------------------- data
    data_path = Path(resolve_dataset(cfg.data, progress=progress)).resolve()
    if saved is not None and saved[2]:  # e.g. where the default (data.path "") resolved to
        check_resume(run_dir, saved[0], {}, {}, force, saved[2], str(data_path))
    pipe = model_pipeline(cfg)
    source = ChunkSource(data_path, pipe, tr.seed)  # opened once; each split indexed once
    info = source.info("train")
    loader = source.loader("train", tr.batch_size, tr.num_workers)
    val_loader = None
    if source.has_split("val"):
        # the fixed validation set (the same for every trainer.seed); its last batch is padded
        # (rows with valid=False count in no metric), so a whole number of devices always works
        val = source.info("val")
        n_val = val["samples_per_epoch"]
        val_bs = -(-min(tr.batch_size, n_val) // n_dev) * n_dev
        val_loader = source.loader("val", val_bs)
        n_batches = -(-n_val // (val_bs * jax.process_count()))  # per process
        print(
            f"validation: {n_val} fixed chunks of {val['episodes']} episodes "
            f"(pipeline.split_seed {pipe.split_seed}), {n_batches} batches of {val_bs}; "
            f"each eval reads {min(tr.eval_batches or n_batches, n_batches)} of them"
        )
    else:
        print(
            f"{data_path}: {source.store.num_episodes} episode(s), no validation split "
            f"(one episode in {pipe.val_every} goes to validation): val metrics are skipped"
        )

    # ---------------------------------------------------------------- model, optimizer, state
    method = get_method(cfg.method)
    model = build_model(cfg)
    _, template, _ = nnx.split(model, nnx.Param, ...)
    optim = tr.optim()
    tx = make_optimizer(optim, nnx.to_pure_dict(template), frozen(model))
    graphdef, rest, state = init_state(model, tx, tr.seed)
    batch_keys = model.batch_keys  # what the step moves to the devices (exumi_jax.batch)
    del model
    release_host_memory(clear_jax_caches=True)  # the eager initialisers' programs (see memory.py)
    bind = ModelBinder(graphdef, template, rest)
    dtype = jnp.bfloat16 if tr.compute_dtype == "bfloat16" else jnp.float32
    train_step = make_train_step(bind, tx, tr.ema_decay, dtype, method.post_update(cfg))
    evaluator = method.evaluator(bind, cfg)

    # ---------------------------------------------------------------- resume
    data_it = iter(loader)
    meta = {
        "config": config,
        "data_path": str(data_path),
        "action_stats": info["action_stats"],
        "pipeline": {k: v for k, v in info.items() if k != "action_stats"},
    }
    restored = ckpt.restore(state, data_it)
    if restored is not None:
        step0, state, old_meta = restored
        if saved is not None and step0 != saved[0] and "config" in old_meta:
            check_resume(
                run_dir,
                step0,
                old_meta["config"],
                config,
                force,
                old_meta.get("data_path"),
                str(data_path),
            )
        print(f"resumed from {ckpt.dir}/{step0}")
        if primary and (n := trim_metrics(run_dir, step0)):
            print(f"metrics.jsonl: dropped {n} rows after step {step0} (logged again on the way)")
    elif primary and (old := set_aside_metrics(run_dir)) is not None:
        print(f"fresh start: the previous metrics.jsonl is kept as {old}")
    state = replicate(state, mesh)
    if primary:
        (run_dir / "config.json").write_text(json.dumps(config, indent=2))

    # ---------------------------------------------------------------- train loop
    logger = MetricsLogger(run_dir, cfg.wandb, config=config)
    eval_key = jax.random.fold_in(jax.random.wrap_key_data(jnp.asarray(state["rng"])), 0x5EED)
    last_train, last_eval = {}, {}
    step = int(state["step"])
    bar = tqdm(total=tr.max_steps, initial=step, desc="pretrain", unit="step", disable=not progress)
    wait, t_log, n_log = 0.0, time.perf_counter(), 0
    trimmed = False
    try:
        end = tr.max_steps if stop_at is None else min(stop_at, tr.max_steps)
        while step < end:
            t0 = time.perf_counter()
            host = next(data_it)
            wait += time.perf_counter() - t0
            state, metrics = train_step(state, shard_batch(host, mesh, batch_keys))
            if not trimmed:  # that call compiled the step: give the compiler's heap back
                release_host_memory()
                trimmed = True
            step += 1
            n_log += 1
            bar.update(1)
            if step % tr.log_every == 0 or step == tr.max_steps:
                metrics = jax.device_get(metrics)
                dt = time.perf_counter() - t_log
                last_train = {
                    f"train/{k}": float(v) for k, v in metrics.items() if k != "grad_norm"
                }
                last_train.update(
                    grad_norm=float(metrics["grad_norm"]),
                    lr=float(lr_schedule(optim)(step)),
                    samples_per_s=n_log * tr.batch_size / dt,
                    data_wait_s=wait / n_log,
                )
                logger.log(step, last_train)
                bar.set_postfix(loss=f"{last_train['train/loss']:.4f}")
                wait, t_log, n_log = 0.0, time.perf_counter(), 0
            if val_loader is not None and (step % tr.eval_every == 0 or step == tr.max_steps):
                last_eval, panel = evaluate(
                    evaluator, state["ema"], val_loader, mesh, eval_key, tr.eval_batches, batch_keys
                )
                if last_eval:
                    logger.log(step, last_eval)
                if panel is not None:
                    png = save_panel(run_dir / "panels" / f"step_{step:07d}.png", *panel)
                    logger.image(step, "val/panel", png)
            if step % tr.checkpoint_every == 0 or step in (tr.max_steps, end):
                ckpt.save(step, state, data_it, meta)
    finally:
        bar.close()
        ckpt.wait()
        logger.close()
        if hasattr(data_it, "close"):
            data_it.close()
    out = {
        "step": step,
        "train": last_train,
        "eval": last_eval,
        "checkpoints": str(ckpt.dir),
        "data_path": str(data_path),
        "acceptance_rate": info["acceptance_rate"],
    }
    if return_state:
        out["state"] = state
    return out


def _jsonable(x: Any) -> Any:
    return json.loads(json.dumps(x, default=lambda o: list(o) if isinstance(o, tuple) else str(o)))
