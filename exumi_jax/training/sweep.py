"""The pretraining ablation sweep: the same data, seeds and budget for each ablation, one run
after another through :func:`exumi_jax.training.pretrain.run`, and the paper's MSE table.

    rows = run_sweep(cfg)         # cfg: SweepConfig (configs/sweep.yaml)
    write_results(rows, cfg.out)  # results.csv, table.md, table.png
    probes = run_probes(cfg)      # probes=true: probe_results.csv, probe_table.md

``baselines=[byol]`` also trains the BYOL baseline (``method=byol``) for every seed with the same
data and budget, in ``out/runs/byol_seed<seed>``; it predicts no frames, so it has no row in the
MSE table, only in the probe table. ``probes=true`` probes every run's encoder
(:mod:`exumi_jax.training.probe`) and, per seed, the floors (a randomly initialised TPP of
``model.*``, and the raw current frame: ``pixels``), on the same data, training chunks and validation chunks; a probe already written for a
run's final step is not redone.

Each (ablation, seed) trains in ``out/runs/<ablation>_seed<seed>``; ``wall_s`` is the time
sweeps spent on it, summed over interrupted and resumed invocations. A run whose last eval row
is at ``trainer.max_steps`` is finished and not rerun; any other existing run dir is resumed
from its checkpoints (``run`` does that). Results are read from each run's ``metrics.jsonl``
(its last eval row), never from what a run printed. The baselines (persistence, mean frame) are
the runs' own ``val/mse_persistence`` / ``val/mse_mean_frame``: every run is evaluated on the
same fixed validation chunks (the validation set depends on the data and ``pipeline``, not on
the seed or the ablation), and a sweep whose runs disagree on them is an error.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from exumi_jax.cli import CONFIG_DIR, to_dataclass
from exumi_jax.data.pipeline import PipelineConfig
from exumi_jax.models.byol import BYOLConfig
from exumi_jax.sim.default_dataset import DataConfig
from exumi_jax.training.config import (
    WANDB_MODES,
    AblationConfig,
    ModelConfig,
    PretrainConfig,
    TrainerConfig,
)

__all__ = [
    "ABLATIONS",
    "SweepConfig",
    "load_ablation",
    "run_config",
    "last_eval",
    "run_sweep",
    "run_probes",
]

# the paper's table "tpp-mse", in its order
ABLATIONS = ("full", "no_action", "no_rgb", "history_only", "no_history")
BASELINES = ("byol",)  # pretraining methods other than TPP a sweep can train beside it
SWEEP_FILE = "sweep.json"  # per run dir: the wall time sweeps spent on it


def load_ablation(name: str) -> AblationConfig:
    """The ablation preset ``configs/ablation/<name>.yaml``; ValueError naming the presets."""
    path = CONFIG_DIR / "ablation" / f"{name}.yaml"
    if not path.is_file():
        have = sorted(p.stem for p in path.parent.glob("*.yaml"))
        raise ValueError(f"unknown ablation {name!r}; the presets are {have}")
    return to_dataclass(yaml.safe_load(path.read_text()) or {}, AblationConfig)


@dataclass
class SweepConfig:
    """``configs/sweep.yaml``: which ablations and seeds, and the pretraining settings every
    run shares (the same groups and keys as ``experiments.pretrain``)."""

    out: str = "???"
    seeds: list[int] = field(default_factory=lambda: [0])
    ablations: list[str] = field(default_factory=lambda: list(ABLATIONS))
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    baselines: list[str] = field(default_factory=list)  # [byol]: train BYOL per seed too
    byol: BYOLConfig = field(default_factory=BYOLConfig)
    probes: bool = False  # probe every run's encoder and a random-init floor per seed
    probe_train_chunks: int = 2048
    wandb: str = "disabled"  # offline | online | disabled, for every run
    progress: bool = True

    def __post_init__(self) -> None:
        p = []
        if not self.seeds:
            p.append("seeds must name at least one seed")
        if len(set(self.seeds)) != len(self.seeds):
            p.append(f"seeds must be distinct, got {list(self.seeds)}")
        if not self.ablations:
            p.append("ablations must name at least one ablation")
        if len(set(self.ablations)) != len(self.ablations):
            p.append(f"ablations must be distinct, got {list(self.ablations)}")
        for name in self.ablations:
            try:
                load_ablation(name)
            except ValueError as err:
                p.append(str(err))
        if self.wandb not in WANDB_MODES:
            p.append(f"wandb must be offline, online or disabled, got {self.wandb!r}")
        if unknown := [b for b in self.baselines if b not in BASELINES]:
            p.append(f"baselines can be {list(BASELINES)}, got {unknown}")
        if self.probe_train_chunks < 1:
            p.append(f"probe_train_chunks must be >= 1, got {self.probe_train_chunks}")
        if p:
            raise ValueError("; ".join(p))


def run_dir_of(cfg: SweepConfig, ablation: str, seed: int) -> Path:
    return Path(cfg.out) / "runs" / f"{ablation}_seed{seed}"


def run_config(cfg: SweepConfig, name: str, seed: int) -> PretrainConfig:
    """The pretraining config of one run: the sweep's shared settings, the ablation preset (or
    the baseline method ``name``), ``trainer.seed = seed``, its own run dir."""
    baseline = name in BASELINES
    return PretrainConfig(
        method=name if baseline else "tpp",
        data=cfg.data,
        model=cfg.model,
        trainer=replace(cfg.trainer, seed=seed),
        ablation=AblationConfig() if baseline else load_ablation(name),
        pipeline=cfg.pipeline,
        byol=cfg.byol,
        run_dir=str(run_dir_of(cfg, name, seed)),
        wandb=cfg.wandb,
    )


def last_eval(run_dir: str | Path) -> dict[str, Any] | None:
    """The last eval row (one with ``val/`` keys) of ``run_dir/metrics.jsonl``, or None."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        return None
    row = None
    for line in path.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            if any(k.startswith("val/") for k in r):
                row = r
    return row


def _sweep_state(run_dir: Path) -> dict[str, Any]:
    path = run_dir / SWEEP_FILE
    return json.loads(path.read_text()) if path.is_file() else {"wall_s": 0.0}


def _save_state(run_dir: Path, state: dict[str, Any]) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / SWEEP_FILE).write_text(json.dumps(state, indent=2))


def run_sweep(cfg: SweepConfig, train=None) -> list[dict[str, Any]]:
    """Train every (ablation or baseline, seed) not finished yet, one after another; returns one
    result row per TPP run (see :func:`result_row`; the baselines have no MSE). ``train``: the
    training function (default :func:`exumi_jax.training.pretrain.run`), for tests."""
    if train is None:
        from exumi_jax.training.pretrain import run as train
    steps = cfg.trainer.max_steps
    rows = []
    jobs = [(a, s) for a in [*cfg.ablations, *cfg.baselines] for s in cfg.seeds]
    for i, (ablation, seed) in enumerate(jobs):
        run_dir = run_dir_of(cfg, ablation, seed)
        state = _sweep_state(run_dir)
        ev = last_eval(run_dir)
        tag = f"[{i + 1}/{len(jobs)}] {ablation} seed {seed}"
        if ev is not None and ev["step"] == steps:
            print(f"{tag}: finished before, not rerun ({run_dir})")
        else:
            print(f"{tag}: training {steps} steps in {run_dir}", flush=True)
            t0 = time.perf_counter()
            try:
                train(run_config(cfg, ablation, seed), progress=cfg.progress)
            finally:  # an interrupted run keeps the time it spent, and resumes next time
                state["wall_s"] = state.get("wall_s", 0.0) + time.perf_counter() - t0
                _save_state(run_dir, state)
            ev = last_eval(run_dir)
        if ev is None:
            raise RuntimeError(
                f"{run_dir}: no eval row in metrics.jsonl; the data has no validation split "
                "(see pipeline.val_every), so the sweep has nothing to compare"
            )
        if ablation not in BASELINES:
            rows.append(result_row(ablation, seed, ev, state, run_dir))
    _check_same_baselines(rows)
    return rows


def result_row(
    ablation: str, seed: int, ev: dict[str, Any], state: dict[str, Any], run_dir: Path
) -> dict[str, Any]:
    """One line of ``results.csv``."""
    ab = load_ablation(ablation)
    per_step = ev.get("val/mse_per_step") or []
    return {
        "ablation": ablation,
        "seed": seed,
        "use_history": ab.use_history,
        "use_action": ab.use_action,
        "use_rgb": ab.use_rgb,
        "val_mse": ev["val/mse"],
        "val_mse_shuffled_actions": ev["val/mse_shuffled_actions"],
        "val_mse_sample": ev.get("val/mse_sample", float("nan")),
        "val_mse_persistence": ev["val/mse_persistence"],
        "val_mse_mean_frame": ev["val/mse_mean_frame"],
        **{f"val_mse_t{j + 1}": v for j, v in enumerate(per_step)},
        **{f"pers_t{j + 1}": v for j, v in enumerate(ev.get("val/mse_persistence_per_step", []))},
        "val_chunks": int(ev.get("val/chunks", 0)),
        "steps": int(ev["step"]),
        "wall_s": round(float(state.get("wall_s", 0.0)), 1),
        "run_dir": str(run_dir),
    }


def _check_same_baselines(rows: list[dict[str, Any]]) -> None:
    """Every run must have been scored on the same validation chunks."""
    for key in ("val_mse_persistence", "val_mse_mean_frame", "val_chunks"):
        values = np.array([r[key] for r in rows], dtype=np.float64)
        if len(values) and not np.allclose(values, values[0], rtol=1e-5, atol=0):
            raise RuntimeError(
                f"the runs were not evaluated on the same validation chunks ({key} differs: "
                f"{sorted(set(values.tolist()))}); give every run the same data and pipeline"
            )


def run_probes(cfg: SweepConfig, probe=None) -> list[dict[str, Any]]:
    """Probe every run of the sweep (trained by :func:`run_sweep`) and, per seed, the floors (a
    random-init TPP and the raw current frame, ``pixels``); returns one row per (encoder, seed)
    with its ``probe.json`` (see :mod:`exumi_jax.training.probe`). A run whose ``probe.json``
    is of its last eval step is not probed again. ``probe``: the probing function, for tests."""
    from exumi_jax.training.probe import FLOORS, ProbeConfig, run_probe

    probe = probe or run_probe
    out = []
    names = [*cfg.ablations, *cfg.baselines, *FLOORS]
    for name in names:
        for seed in cfg.seeds:
            run_dir = run_dir_of(cfg, name, seed)
            result_path = run_dir / "probe" / "probe.json"
            step = None if name in FLOORS else (last_eval(run_dir) or {}).get("step")
            if result_path.is_file():
                result = json.loads(result_path.read_text())
                if result.get("step") == step:
                    out.append(_probe_row(name, seed, result))
                    continue
            print(f"probe {name} seed {seed}", flush=True)
            pcfg = ProbeConfig(
                encoder=name if name in FLOORS else str(run_dir),
                out=str(run_dir / "probe"),
                data=cfg.data,
                model=cfg.model,
                pipeline=cfg.pipeline,
                seed=seed,
                train_chunks=cfg.probe_train_chunks,
                progress=cfg.progress,
            )
            out.append(_probe_row(name, seed, probe(pcfg)))
    return out


def _probe_row(name: str, seed: int, result: dict[str, Any]) -> dict[str, Any]:
    """A probe result under the sweep's name for its encoder (``full``, ``byol``, ``random``);
    ``encoder_path`` is the run dir it was loaded from."""
    return {**result, "encoder": name, "encoder_path": result["encoder"], "seed": seed}
