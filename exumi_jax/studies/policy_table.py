"""The policy table: vision only against touch learned directly against frozen pretrained
encoders (BYOL, TPP) and a random-init control, on the simulated tactile tasks, with many and
with few demonstrations, several training seeds and paired statistics.

    python -m experiments.policy_table out=DIR [tasks=[pull_drawer,peg_in_hole]] [demos=[150,30]]
        [arms=[vision,direct,byol,tpp_tokens,tpp_vae,random_tpp]] [seeds=[0,1,2]] [episodes=100]

1. pretrain TPP and BYOL once on the play data (the sweep's run configs with the ``full``
   ablation and the ``byol`` baseline: ``DIR/pretrain/runs/{full,byol}_seed<S>``), only the
   encoders the arms read, and check that they give the features the arms read (TPP's fusion
   tokens need a run pretrained with ``model.condition_dropout`` > 0, the default);
2. collect the scripted expert's demonstrations per task (``DIR/demos/<task>.zarr``, the most
   any setting uses; a setting of N demos trains on the first N);
3. train a policy per (task, demos, arm, training seed) in ``DIR/runs/<task>_d<N>_<arm>_s<S>``
   (``trainer.seed=S``; the arms' settings: :data:`ARMS`); seed by seed, every arm of a seed
   before the next seed, so an interrupted table already compares every arm;
4. evaluate each on ``episodes`` episodes from ``eval_seed`` (the same episode seeds for every
   arm and training seed: ``DIR/evals/<task>_d<N>_<arm>_s<S>/eval.json``), and the scripted
   expert, the blind expert and the random floor once per task (``DIR/evals/<task>_<name>``);
5. write ``DIR/outcomes.csv`` (one row per evaluated episode), ``DIR/results.csv`` (one row per
   (task, demos, arm), with the paired comparisons against ``vision`` and ``direct``) and
   ``DIR/table.md`` (:mod:`exumi_jax.studies.policy_table_report`).

Finished work is not redone: a policy whose newest checkpoint is at ``trainer.max_steps`` is
not retrained (an interrupted one resumes), an ``eval.json`` of the same policy step, seeds and
episode count is reused. The report is rewritten after every evaluated policy, so an
interrupted table already holds what it has evaluated.

``ledger=PATH`` (e.g. ``docs/results/policy_table_outcomes.csv``) carries a table across
sittings that do not share ``out`` (a table of a day's compute in sessions of a few hours): the
per-episode outcomes of earlier sittings, ``outcomes.csv``'s columns plus ``train_s`` (the
policy's training seconds) and ``commit``. A cell (task, demos, arm, training seed; a scripted
reference per task) found there is taken as done and not trained again, provided it holds exactly
this table's episode seeds (otherwise the launcher refuses, naming the cell); each cell
evaluated here is added to it as soon as it is evaluated (a staged write: the file is replaced
whole). The report covers every cell of the ledger. The pretraining is not in the ledger: each
sitting pretrains again from the same seed (the same encoder on the same machine and
versions). ``wall_s`` per run is the time this launcher spent training it. The run
dirs do not name the readout or the features: another ``readout`` needs another ``out``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

from exumi_jax.data.policy_samples import PolicyDataConfig
from exumi_jax.engine.config import TrainerConfig, WandbConfig
from exumi_jax.engine.logger import log_study, study_wandb
from exumi_jax.models.policy import PolicyConfig
from exumi_jax.models.readout import READOUTS
from exumi_jax.policy.config import PolicyTrainConfig, policy_trainer
from exumi_jax.pretraining.config import ModelConfig
from exumi_jax.pretraining.model import checkpoint_step
from exumi_jax.sim.default_dataset import DataConfig
from exumi_jax.sim.tasks import TASKS, WORLD, TaskConfig, make_expert, make_task
from exumi_jax.sim.tasks.demos import EVAL_SEED, collect_demos, evaluate
from exumi_jax.sim.tasks.peg_in_hole import CHAMFER, CLEARANCE
from exumi_jax.sim.tasks.rollout import RandomController
from exumi_jax.studies.policy_ledger import Ledger
from exumi_jax.studies.policy_table_report import SCRIPTED, outcome_rows, write_report

__all__ = ["Arm", "ARMS", "DEFAULT_ARMS", "PolicyTableConfig", "policy_config", "run_table",
           "episode_conditions"]  # fmt: skip

TABLE_READOUT = "<readout>"  # an Arm's readout: the table's ``readout`` key
RANDOM_FEATURES = "<random_features>"  # an Arm's features: the table's ``random_features`` key
TPP_FEATURES = ("vae_latent", "fusion_tokens", "pooled")


@dataclass(frozen=True)
class Arm:
    """One arm: the :class:`PolicyTrainConfig` settings of its policies. ``tactile``: its
    ``tactile``; ``features``: ``policy.tactile.features`` (``""`` for the arms without a frozen
    encoder; :data:`RANDOM_FEATURES`: the table's ``random_features``); ``readout``:
    ``policy.tactile.readout`` (:data:`TABLE_READOUT`: the table's ``readout``; ``""``: as
    ``policy.tactile`` has it; a ``pooled`` vector is always read by ``mean``); ``random_init``:
    ``encoder_random_init``; ``direct_keypoints``: ``policy.direct.keypoints`` (0: as
    ``policy.direct`` has it)."""

    label: str
    tactile: str
    features: str = ""
    readout: str = ""
    random_init: bool = False
    direct_keypoints: int = 0


# every arm the table knows; DEFAULT_ARMS are the table's default ``arms``
ARMS: dict[str, Arm] = {
    "vision": Arm("vision only", "none"),
    # direct touch's best readout: spatial-softmax keypoints on its conv map (60 % against 38 %
    # mean-pooled on peg_in_hole, docs/results/policy_keypoints.md)
    "direct": Arm("touch, learned directly", "direct", direct_keypoints=16),
    "byol": Arm("frozen BYOL, feature map", "byol", "feature_map", TABLE_READOUT),
    "tpp_tokens": Arm("frozen TPP, fusion tokens", "tpp", "fusion_tokens", TABLE_READOUT),
    "tpp_vae": Arm("frozen TPP, VAE latent", "tpp", "vae_latent", TABLE_READOUT),
    # the control: TPP's architecture freshly initialised from trainer.seed, read the same way
    "random_tpp": Arm("random-init TPP (control)", "tpp", RANDOM_FEATURES, TABLE_READOUT, True),
    "tpp_pooled": Arm("frozen TPP, pooled", "tpp", "pooled", "mean"),
}
DEFAULT_ARMS = ["vision", "direct", "byol", "tpp_tokens", "tpp_vae", "random_tpp"]


@dataclass
class PolicyTableConfig:
    """``configs/policy_table.yaml``; see the module docstring. ``arms``: names of
    :data:`ARMS`; ``readout``: how the frozen-encoder arms read their feature map
    (``attention`` | ``keypoints`` | ``mean``); ``random_features``: what ``random_tpp`` reads;
    ``seeds``: the training seeds (``trainer.seed``) of every arm; ``episodes`` evaluation
    episodes from ``eval_seed``. ``pretrain_trainer`` and ``model`` / ``pretrain_data`` are the
    pretraining runs' (the groups of ``experiments.pretrain``); ``trainer`` / ``policy`` /
    ``policy_data`` (the episode split and the width-change weighting of
    :class:`PolicyDataConfig`) every policy's, before its arm's settings."""

    out: str = "???"
    tasks: list[str] = field(default_factory=lambda: ["pull_drawer", "peg_in_hole"])
    arms: list[str] = field(default_factory=lambda: list(DEFAULT_ARMS))
    readout: str = "keypoints"
    random_features: str = "vae_latent"
    demos: list[int] = field(default_factory=lambda: [150, 30])
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    episodes: int = 100
    eval_seed: int = EVAL_SEED
    pretrain_seed: int = 0
    pretrain_data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    pretrain_trainer: TrainerConfig = field(default_factory=TrainerConfig)
    env: TaskConfig = field(default_factory=TaskConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    trainer: TrainerConfig = field(default_factory=policy_trainer)
    policy_data: PolicyDataConfig = field(default_factory=PolicyDataConfig)
    # per task, fields of policy_data that differ for it (e.g. the drawer's squeeze weighting,
    # which would swamp put_ball, whose re-grasps change the width in half of its steps)
    task_policy_data: dict[str, dict[str, Any]] = field(default_factory=dict)
    # wandb=offline|online|disabled (disabled by default): every run, grouped under the table
    wandb: WandbConfig = field(default_factory=lambda: WandbConfig(mode="disabled"))
    progress: bool = True
    # outcomes of earlier sittings, extended with this one's (see the module docstring)
    ledger: str = ""

    def __post_init__(self) -> None:
        p = []
        if bad := [t for t in self.tasks if t not in TASKS]:
            p.append(f"tasks must be among {sorted(TASKS)}, got {bad}")
        if bad := [a for a in self.arms if a not in ARMS]:
            p.append(f"unknown arms {bad}: the arms are {list(ARMS)}")
        if len(set(self.arms)) != len(self.arms) or len(set(self.seeds)) != len(self.seeds):
            p.append(f"arms and seeds must not repeat, got {self.arms} and {self.seeds}")
        if not self.tasks or not self.arms or not self.demos or min(self.demos) < 2:
            p.append("tasks, arms and demos must be non-empty, every demos setting >= 2")
        if not self.seeds or min(self.seeds) < 0:
            p.append(f"seeds must be non-empty and >= 0, got {self.seeds}")
        if self.readout not in READOUTS:
            p.append(f"readout must be one of {READOUTS}, got {self.readout!r}")
        if self.random_features not in TPP_FEATURES:
            p.append(f"random_features must be one of {TPP_FEATURES}, got {self.random_features!r}")
        if self.episodes < 1:
            p.append(f"episodes must be >= 1, got {self.episodes}")
        self.wandb = WandbConfig.of(self.wandb)
        p += self.wandb.problems()
        if self.env.tactile_resolution != self.model.resolution:
            p.append(
                f"env.tactile_resolution {self.env.tactile_resolution} must equal the encoders' "
                f"model.resolution {self.model.resolution}"
            )
        for task, fields in self.task_policy_data.items():
            if task not in TASKS:
                p.append(f"task_policy_data: unknown task {task!r} (tasks: {sorted(TASKS)})")
                continue
            try:
                self.data_for(task)
            except (TypeError, ValueError) as err:
                p.append(f"task_policy_data.{task} {dict(fields)}: {err}")
        if p:
            raise ValueError("; ".join(p))

    def data_for(self, task: str) -> PolicyDataConfig:
        """``policy_data`` with the task's ``task_policy_data`` fields."""
        return replace(self.policy_data, **dict(self.task_policy_data.get(task, {})))


def policy_config(
    cfg: PolicyTableConfig, task: str, demos: int, arm: str, seed: int,
    encoders: dict[str, str], demos_path: str | Path, run_dir: str | Path,
) -> PolicyTrainConfig:  # fmt: skip
    """The :class:`PolicyTrainConfig` of arm ``arm``'s policy of training seed ``seed`` on the
    first ``demos`` demonstrations of ``task`` (``encoders``: the pretraining run per tactile)."""
    a = ARMS[arm]
    policy = cfg.policy
    if a.features:
        features = cfg.random_features if a.features == RANDOM_FEATURES else a.features
        readout = cfg.readout if a.readout == TABLE_READOUT else a.readout
        readout = "mean" if features == "pooled" else readout or policy.tactile.readout
        policy = replace(policy, tactile=replace(policy.tactile, features=features,
                                                 readout=readout))  # fmt: skip
    if a.direct_keypoints:
        policy = replace(policy, direct=replace(policy.direct, keypoints=a.direct_keypoints))
    return PolicyTrainConfig(
        task=task, tactile=a.tactile, encoder_checkpoint=encoders.get(a.tactile, ""),
        encoder_random_init=a.random_init, demos=str(demos_path), max_demos=demos, env=cfg.env,
        policy=policy, trainer=replace(cfg.trainer, seed=seed), policy_data=cfg.data_for(task),
        run_dir=str(run_dir), wandb=study_wandb(cfg.out, cfg.wandb),
    )  # fmt: skip


def _pretrain(cfg: PolicyTableConfig, train=None) -> dict[str, str]:
    """Run dirs of the encoders the arms read (TPP: the ``full`` ablation; BYOL), each trained
    through the sweep's run config unless its last eval is at ``pretrain_trainer.max_steps``."""
    from exumi_jax.studies.sweep import SweepConfig, last_eval, run_config, run_dir_of

    default_train = train is None
    sweep = SweepConfig(
        out=str(Path(cfg.out) / "pretrain"), seeds=[cfg.pretrain_seed], ablations=["full"],
        data=cfg.pretrain_data, model=cfg.model, trainer=cfg.pretrain_trainer,
        wandb=study_wandb(cfg.out, cfg.wandb),
        progress=cfg.progress,
    )  # fmt: skip
    needed = {ARMS[a].tactile for a in cfg.arms}
    dirs = {}
    for tactile, name in (("tpp", "full"), ("byol", "byol")):
        if tactile not in needed:
            continue
        run_dir = run_dir_of(sweep, name, cfg.pretrain_seed)
        ev = last_eval(run_dir)
        if ev is None or ev["step"] != cfg.pretrain_trainer.max_steps:
            print(f"pretrain {tactile} on the play data in {run_dir}", flush=True)
            if default_train:
                from exumi_jax.pretraining.trainer import run
                from exumi_jax.sim.default_dataset import resolve_dataset

                train = partial(
                    run, data_path=resolve_dataset(cfg.pretrain_data, progress=cfg.progress)
                )
                default_train = False
            train(run_config(sweep, name, cfg.pretrain_seed), progress=cfg.progress)
        dirs[tactile] = str(run_dir)
    _check_features(cfg, dirs)
    return dirs


def _check_features(cfg: PolicyTableConfig, encoders: dict[str, str]) -> None:
    """Refuse, before any policy trains, a frozen arm whose trained encoder cannot give its
    features (the trainer's own check: e.g. TPP's fusion tokens from a run pretrained without
    ``model.condition_dropout``, whose null embeddings they would read untrained)."""
    from exumi_jax.policy.trainer import frozen_features
    from exumi_jax.pretraining.model import load_run

    wanted: dict[str, set[str]] = {}
    for a in (ARMS[name] for name in cfg.arms):
        if a.features and not a.random_init:
            wanted.setdefault(a.tactile, set()).add(a.features)
    for tactile, features in wanted.items():
        encoder = load_run(encoders[tactile])[0]
        for f in sorted(features):
            frozen_features(encoder, f, encoders[tactile], trained=True)


# the per-episode hidden condition of a task, from its privileged state at the reset (the
# state at the end can differ: a peg guided into the hole moves along the pads). A peg held
# within the chamfer and the hole's play of the pads' centre goes in when the hand aims by eye
# at the pads; further off it lands on the plate unless the pads tell where it sits.
PEG_WITHIN = CHAMFER + CLEARANCE  # m
CONDITIONS = {
    "pull_drawer": lambda s: str(s["load"]),  # heavy | light
    "peg_in_hole": lambda s: (
        "within_chamfer" if abs(s["offset_m"]) <= PEG_WITHIN else "off_chamfer"
    ),
    "put_ball": lambda s: str(s["softness"]),  # soft | firm
    "open_bottle": lambda s: str(s["cap"]),  # tight | loose
}


def episode_conditions(task: str, env, seeds) -> dict[int, str]:
    """The hidden condition of each episode seed of ``task`` (:data:`CONDITIONS`; ``{}`` for a
    task without a categorical one)."""
    if task not in CONDITIONS:
        return {}
    out = {}
    for s in seeds:
        env.reset(int(s))
        out[int(s)] = CONDITIONS[task](env.privileged())
    return out


def _policy_step(run_dir: Path) -> int | None:
    """The newest checkpoint's step of a policy run (None: none yet)."""
    try:
        return checkpoint_step(run_dir)
    except FileNotFoundError:
        return None


def _train_policy(pcfg: PolicyTrainConfig, progress: bool) -> None:
    from exumi_jax.policy.trainer import run

    run(pcfg, progress=progress)


def _evaluate_policy(run_dir: Path, task: str, cfg: PolicyTableConfig, ev_dir: Path,
                     label: str) -> dict[str, Any]:  # fmt: skip
    from exumi_jax.policy.runner import PolicyController
    from exumi_jax.policy.trainer import load_policy

    policy = load_policy(run_dir)
    return evaluate(make_task(task, policy.env), PolicyController(policy), cfg.episodes,
                    cfg.eval_seed, ev_dir, gifs=2, progress=cfg.progress, label=label)  # fmt: skip


def _eval_cached(out: Path, step: int | None, cfg: PolicyTableConfig) -> dict | None:
    path = out / "eval.json"
    if not path.is_file():
        return None
    r = json.loads(path.read_text())
    same = r.get("episodes") == cfg.episodes and r.get("seed") == cfg.eval_seed
    return r if same and r.get("policy_step") == step else None


def _save_eval(ev_dir: Path, result: dict, step: int | None) -> None:
    result["policy_step"] = step
    ev_dir.mkdir(parents=True, exist_ok=True)
    (ev_dir / "eval.json").write_text(json.dumps(result, indent=1) + "\n")


def _scripted(cfg: PolicyTableConfig, task: str, env, out: Path) -> dict[str, dict]:
    results = {}
    for name in SCRIPTED:
        ev_dir = out / "evals" / f"{task}_{name}"
        r = _eval_cached(ev_dir, None, cfg)
        if r is None:
            ctrl = RandomController(env) if name == "random" else make_expert(
                env, blind=name == "expert_blind")  # fmt: skip
            r = evaluate(env, ctrl, cfg.episodes, cfg.eval_seed, ev_dir, gifs=2,
                         progress=cfg.progress, label=name)  # fmt: skip
            _save_eval(ev_dir, r, None)
        results[name] = r
    return results


def _train_and_eval(cfg, task, n, arm, seed, encoders, demos, out) -> tuple[dict, float]:
    """The eval result of one policy and the launcher's training time of it (s)."""
    name = f"{task}_d{n}_{arm}_s{seed}"
    run_dir = out / "runs" / name
    state_path = run_dir / "table.json"
    state = json.loads(state_path.read_text()) if state_path.is_file() else {}
    if _policy_step(run_dir) != cfg.trainer.max_steps:
        print(f"train {name} ({cfg.trainer.max_steps} steps)", flush=True)
        pcfg = policy_config(cfg, task, n, arm, seed, encoders, demos, run_dir)
        t0 = time.perf_counter()
        try:
            _train_policy(pcfg, cfg.progress)
        finally:  # (run_dir may not exist when training failed at its start)
            run_dir.mkdir(parents=True, exist_ok=True)
            state["wall_s"] = state.get("wall_s", 0.0) + time.perf_counter() - t0
            state_path.write_text(json.dumps(state))
    step = _policy_step(run_dir)
    ev_dir = out / "evals" / name
    r = _eval_cached(ev_dir, step, cfg)
    if r is None:
        r = _evaluate_policy(run_dir, task, cfg, ev_dir, name)
        _save_eval(ev_dir, r, step)
    return r, float(state.get("wall_s", 0.0))


def run_table(cfg: PolicyTableConfig) -> list[dict[str, Any]]:
    """Everything of the module docstring; returns the rows of ``results.csv``."""
    out = Path(cfg.out)
    t_start = time.perf_counter()
    ledger = Ledger(cfg.ledger, WORLD)
    episode_seeds = range(cfg.eval_seed, cfg.eval_seed + cfg.episodes)
    labels = {name: a.label for name, a in ARMS.items()}

    def report() -> list[dict[str, Any]]:
        outcomes, wall = ledger.outcomes()
        return write_report(outcomes, wall, out, labels, time.perf_counter() - t_start,
                            commits=ledger.commits() if cfg.ledger else None)  # fmt: skip

    todo = [(t, n, a, s) for t in cfg.tasks for n in cfg.demos for s in cfg.seeds for a in cfg.arms
            if ledger.get((t, n, a, s), episode_seeds) is None]  # fmt: skip
    encoders = _pretrain(cfg) if todo else {}
    for task in cfg.tasks:
        demos = out / "demos" / f"{task}.zarr"
        scripted_done = all(ledger.get((task, 0, name, -1), episode_seeds) is not None
                            for name in SCRIPTED)  # fmt: skip
        if scripted_done and not any(c[0] == task for c in todo):
            continue
        if not demos.exists() and any(c[0] == task for c in todo):
            collect_demos(task, demos, max(cfg.demos), 0, cfg.env, progress=cfg.progress)
        env = make_task(task, cfg.env)
        conditions = episode_conditions(task, env, episode_seeds)
        if not scripted_done:
            for name, r in _scripted(cfg, task, env, out).items():
                ledger.add((task, 0, name, -1), outcome_rows(task, 0, name, -1, r, conditions), 0.0)
        for n in cfg.demos:
            for seed in cfg.seeds:
                for arm in cfg.arms:
                    if (task, n, arm, seed) not in todo:
                        continue
                    r, wall_s = _train_and_eval(cfg, task, n, arm, seed, encoders, demos, out)
                    rows = outcome_rows(task, n, arm, seed, r, conditions)
                    ledger.add((task, n, arm, seed), rows, wall_s)
                    report()
    rows = report()
    log_study(out, cfg.wandb, {"policy_table": rows, "policy_outcomes": ledger.outcomes()[0]})
    return rows
