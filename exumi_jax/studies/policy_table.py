"""The policy table: vision only vs touch learned directly vs a frozen BYOL or TPP encoder, on
the simulated tactile tasks, with many and with few demonstrations.

    python -m experiments.policy_table out=DIR [tasks=[peg_in_hole]] [demos=[150,30]] ...

1. pretrain TPP and BYOL once on the play data (:func:`~exumi_jax.studies.sweep.run_sweep`
   with ``ablations=[full]``, ``baselines=[byol]``: ``DIR/pretrain/runs/{full,byol}_seed<S>``);
2. collect the scripted expert's demonstrations per task (``DIR/demos/<task>.zarr``, the most
   any setting uses; a setting of N demos trains on the first N);
3. train a policy per (task, demos, tactile) in ``DIR/runs/<task>_d<N>_<tactile>``;
4. evaluate each, and the scripted expert, the blind expert and the random floor, on the same
   ``episodes`` seeds from ``seed`` (``DIR/evals/<name>/eval.json``);
5. write ``DIR/results.csv`` (one row per cell) and ``DIR/table.md`` (tasks as columns; success
   rate with its 95 % Wilson interval; the best learned policy per column in bold).

Finished work is not redone: a policy whose newest checkpoint is at ``trainer.max_steps`` is
not retrained (an interrupted one resumes), an ``eval.json`` of the same policy step, seeds and
episode count is reused. ``wall_s`` per row is the time this launcher spent training it.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

from exumi_jax.data.policy_samples import PolicyDataConfig
from exumi_jax.engine.config import WANDB_MODES, TrainerConfig
from exumi_jax.models.policy import PolicyConfig
from exumi_jax.policy.config import TACTILE, PolicyTrainConfig, policy_trainer
from exumi_jax.pretraining.config import ModelConfig
from exumi_jax.pretraining.model import checkpoint_step
from exumi_jax.sim.default_dataset import DataConfig
from exumi_jax.sim.tasks import TASKS, TaskConfig, make_expert, make_task
from exumi_jax.sim.tasks.demos import EVAL_SEED, collect_demos, evaluate
from exumi_jax.sim.tasks.rollout import RandomController

__all__ = ["PolicyTableConfig", "run_table", "write_table", "by_condition", "LABELS"]

LABELS = {
    "none": "vision only",
    "direct": "vision + touch (direct)",
    "byol": "vision + touch (BYOL, frozen)",
    "tpp": "vision + touch (TPP, frozen)",
    "expert": "scripted expert (privileged)",
    "expert_blind": "scripted expert without the hidden state",
    "random": "random floor",
}
SCRIPTED = ("expert", "expert_blind", "random")


@dataclass
class PolicyTableConfig:
    """``configs/policy_table.yaml``; see the module docstring. ``pretrain_trainer`` and
    ``model`` / ``pretrain_data`` are the pretraining runs' (the groups of ``experiments.pretrain``);
    ``trainer`` / ``policy`` / ``policy_data`` (the episode split and the width-change
    weighting of :class:`PolicyDataConfig`) every policy's."""

    out: str = "???"
    tasks: list[str] = field(default_factory=lambda: list(TASKS))
    tactile: list[str] = field(default_factory=lambda: list(TACTILE))
    demos: list[int] = field(default_factory=lambda: [150, 30])
    episodes: int = 50
    seed: int = EVAL_SEED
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
    wandb: str = "disabled"
    progress: bool = True

    def __post_init__(self) -> None:
        p = []
        if bad := [t for t in self.tasks if t not in TASKS]:
            p.append(f"tasks must be among {sorted(TASKS)}, got {bad}")
        if bad := [t for t in self.tactile if t not in TACTILE]:
            p.append(f"tactile must be among {list(TACTILE)}, got {bad}")
        if not self.tasks or not self.tactile or not self.demos or min(self.demos) < 2:
            p.append("tasks, tactile and demos must be non-empty, every demos setting >= 2")
        if self.episodes < 1:
            p.append(f"episodes must be >= 1, got {self.episodes}")
        if self.wandb not in WANDB_MODES:
            p.append(f"wandb must be one of {WANDB_MODES}, got {self.wandb!r}")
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


def _pretrain(cfg: PolicyTableConfig, train=None) -> dict[str, str]:
    """Run dirs of the encoders the table needs (TPP: the ``full`` ablation; BYOL), each trained
    through the sweep's run config unless its last eval is at ``pretrain_trainer.max_steps``."""
    from exumi_jax.studies.sweep import SweepConfig, last_eval, run_config, run_dir_of

    default_train = train is None
    sweep = SweepConfig(
        out=str(Path(cfg.out) / "pretrain"), seeds=[cfg.pretrain_seed], ablations=["full"],
        data=cfg.pretrain_data, model=cfg.model, trainer=cfg.pretrain_trainer, wandb=cfg.wandb,
        progress=cfg.progress,
    )  # fmt: skip
    dirs = {}
    for tactile, name in (("tpp", "full"), ("byol", "byol")):
        if tactile not in cfg.tactile:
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
    return dirs


def _finished(run_dir: Path, steps: int) -> bool:
    try:
        return checkpoint_step(run_dir) == steps
    except FileNotFoundError:
        return False


def _eval_cached(out: Path, step: int | None, cfg: PolicyTableConfig) -> dict | None:
    path = out / "eval.json"
    if not path.is_file():
        return None
    r = json.loads(path.read_text())
    same = r.get("episodes") == cfg.episodes and r.get("seed") == cfg.seed
    return r if same and r.get("policy_step") == step else None


def run_table(cfg: PolicyTableConfig) -> list[dict[str, Any]]:
    """Everything of the module docstring; returns the rows of ``results.csv``."""
    from exumi_jax.policy.runner import PolicyController
    from exumi_jax.policy.trainer import load_policy
    from exumi_jax.policy.trainer import run as train_policy

    out = Path(cfg.out)
    t_start = time.perf_counter()
    encoders = _pretrain(cfg)
    rows = []
    for task in cfg.tasks:
        demos = out / "demos" / f"{task}.zarr"
        if not demos.exists():
            collect_demos(task, demos, max(cfg.demos), 0, cfg.env, progress=cfg.progress)
        env = make_task(task, cfg.env)
        for name in SCRIPTED:
            ev_dir = out / "evals" / f"{task}_{name}"
            r = _eval_cached(ev_dir, None, cfg)
            if r is None:
                ctrl = RandomController(env) if name == "random" else make_expert(
                    env, blind=name == "expert_blind")  # fmt: skip
                r = evaluate(env, ctrl, cfg.episodes, cfg.seed, ev_dir, gifs=2,
                             progress=cfg.progress, label=name)  # fmt: skip
                _save_eval(ev_dir, r, None)
            rows.append(_row(task, 0, name, r, 0.0, None))
        for n in cfg.demos:
            for tactile in cfg.tactile:
                name = f"{task}_d{n}_{tactile}"
                run_dir = out / "runs" / name
                state_path = run_dir / "table.json"
                state = json.loads(state_path.read_text()) if state_path.is_file() else {}
                if not _finished(run_dir, cfg.trainer.max_steps):
                    print(f"train {name} ({cfg.trainer.max_steps} steps)", flush=True)
                    pcfg = PolicyTrainConfig(
                        task=task, tactile=tactile, encoder_checkpoint=encoders.get(tactile, ""),
                        demos=str(demos), max_demos=n, env=cfg.env, policy=cfg.policy,
                        trainer=cfg.trainer, policy_data=cfg.data_for(task), run_dir=str(run_dir),
                        wandb=cfg.wandb,
                    )  # fmt: skip
                    t0 = time.perf_counter()
                    try:
                        train_policy(pcfg, progress=cfg.progress)
                    finally:  # (run_dir may not exist when training failed at its start)
                        run_dir.mkdir(parents=True, exist_ok=True)
                        state["wall_s"] = state.get("wall_s", 0.0) + time.perf_counter() - t0
                        state_path.write_text(json.dumps(state))
                step = checkpoint_step(run_dir)
                ev_dir = out / "evals" / name
                r = _eval_cached(ev_dir, step, cfg)
                if r is None:
                    policy = load_policy(run_dir)
                    r = evaluate(make_task(task, policy.env), PolicyController(policy),
                                 cfg.episodes, cfg.seed, ev_dir, gifs=2, progress=cfg.progress,
                                 label=name)  # fmt: skip
                    _save_eval(ev_dir, r, step)
                rows.append(_row(task, n, tactile, r, state.get("wall_s", 0.0), run_dir))
    write_table(rows, out, time.perf_counter() - t_start)
    return rows


def _save_eval(ev_dir: Path, result: dict, step: int | None) -> None:
    result["policy_step"] = step
    (ev_dir / "eval.json").write_text(json.dumps(result, indent=1) + "\n")


def by_condition(result: dict[str, Any]) -> str:
    """Successes per value of the episodes' categorical hidden condition (a string field of
    their ``final`` state, e.g. ``pull_drawer``'s load): ``"load=heavy 18/26; load=light
    17/24"``, or ``""`` when the task records none (its hidden state is a number)."""
    outcomes = result.get("outcomes") or []
    if not outcomes:
        return ""
    keys = [k for k, v in outcomes[0].get("final", {}).items() if isinstance(v, str)]
    if not keys:
        return ""
    counts: dict[str, list[int]] = {}
    for o in outcomes:
        c = counts.setdefault(str(o["final"][keys[0]]), [0, 0])
        c[0] += bool(o["success"])
        c[1] += 1
    return "; ".join(f"{keys[0]}={v} {s}/{n}" for v, (s, n) in sorted(counts.items()))


def _row(task, demos, policy, r, wall_s, run_dir) -> dict[str, Any]:
    lo, hi = r["wilson95"]
    return {
        "task": task, "demos": demos, "policy": policy, "success_rate": r["success_rate"],
        "successes": r["successes"], "episodes": r["episodes"], "wilson_lo": lo,
        "wilson_hi": hi, "seed": r["seed"], "wall_s": round(float(wall_s), 1),
        "by_condition": by_condition(r), "run_dir": str(run_dir or ""),
    }  # fmt: skip


def _cell(r: dict[str, Any], bold: bool) -> str:
    text = f"{r['success_rate']:.0%} [{r['wilson_lo']:.0%}-{r['wilson_hi']:.0%}]"
    return f"**{text}**" if bold else text


def write_table(rows: list[dict[str, Any]], out: str | Path, wall_s: float | None = None) -> str:
    """``out/results.csv`` and ``out/table.md``; returns the markdown."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    lines = ["Simulated tasks (exumi_jax.sim.tasks); success rate over the same evaluation "
             "seeds, 95 % Wilson interval in brackets; best learned policy per column in bold."]  # fmt: skip
    if wall_s is not None:
        lines.append(f"Wall time of this invocation: {wall_s / 60:.1f} min.")
    settings = sorted({r["demos"] for r in rows if r["demos"]}, reverse=True)
    for n in settings:
        lines += ["", f"### {n} demonstrations", "", "| policy | " + " | ".join(tasks) + " |",
                  "|---|" + "---|" * len(tasks)]  # fmt: skip
        learned = [r for r in rows if r["demos"] == n]
        best = {t: max((r["success_rate"] for r in learned if r["task"] == t), default=None)
                for t in tasks}  # fmt: skip
        for tactile in dict.fromkeys(r["policy"] for r in learned):
            cells = []
            for t in tasks:
                r = next((x for x in learned if x["task"] == t and x["policy"] == tactile), None)
                cells.append("-" if r is None else _cell(r, r["success_rate"] == best[t] > 0))
            lines.append(f"| {LABELS.get(tactile, tactile)} | " + " | ".join(cells) + " |")
    split = [t for t in tasks if any(r.get("by_condition") for r in rows if r["task"] == t)]
    if split:
        lines += ["", "### successes per hidden condition", "",
                  "| policy | demos | " + " | ".join(split) + " |", "|---|---|" + "---|" * len(split)]  # fmt: skip
        for n in [*settings, 0]:
            for name in dict.fromkeys(r["policy"] for r in rows if r["demos"] == n):
                cells = []
                for t in split:
                    r = next((x for x in rows if x["task"] == t and x["policy"] == name
                              and x["demos"] == n), None)  # fmt: skip
                    cells.append("-" if r is None else r.get("by_condition") or "-")
                label = LABELS.get(name, name)
                lines.append(f"| {label} | {n or '-'} | " + " | ".join(cells) + " |")
    lines += ["", "### scripted references", "", "| policy | " + " | ".join(tasks) + " |",
              "|---|" + "---|" * len(tasks)]  # fmt: skip
    for name in SCRIPTED:
        cells = []
        for t in tasks:
            r = next((x for x in rows if x["task"] == t and x["policy"] == name), None)
            cells.append("-" if r is None else _cell(r, False))
        lines.append(f"| {LABELS[name]} | " + " | ".join(cells) + " |")
    md = "\n".join(lines) + "\n"
    (out / "table.md").write_text(md)
    return md
