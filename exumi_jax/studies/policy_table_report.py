"""The policy table's files: per-episode outcomes, the per-arm summary with paired statistics,
and the markdown table (written by :func:`~exumi_jax.studies.policy_table.run_table`).

``outcomes.csv``: one row per evaluated episode, the columns :data:`OUTCOME_FIELDS`: ``task``,
``demos``, ``arm``, ``seed`` (the policy's training seed), ``episode_seed``, ``success`` (0 | 1),
then ``condition`` (the episode's hidden condition: ``pull_drawer`` ``heavy`` | ``light``,
``peg_in_hole`` ``within_chamfer`` | ``off_chamfer`` (the grasp offset within the chamfer and
the hole's play, 4.5 mm, or further off), ``put_ball`` ``soft`` | ``firm``, ``open_bottle``
``tight`` | ``loose``; empty for a task without one). The scripted references are the arms
``expert``, ``expert_blind`` and ``random`` with ``demos`` 0 and ``seed`` -1 (they train on
nothing and are evaluated once).

``results.csv``: one row per (task, demos, arm): the success rate's mean over training seeds
and its sample standard deviation (ddof 1, with two seeds or more), the per-seed rates in seed
order, the pooled successes (and their 95 % Wilson interval with a single seed), the success per
hidden condition (``success_<condition>``, pooled over seeds), and against ``vision`` and
against ``direct`` (``vs_<arm>_*``, :func:`~exumi_jax.studies.paired_stats.compare` on the pairs
matched by (seed, episode seed)): the difference in points with its bootstrap 95 % interval,
the discordant counts, McNemar's and the bootstrap's two-sided p; ``wall_s``: the training time
summed over the seeds. ``table.md``: its commit, machine, command line and summed training time,
then one table per (task, demos) with the arms as rows, then the scripted references.
"""

from __future__ import annotations

import csv
import os
import platform
import shlex
import subprocess
import sys
from collections.abc import Iterable, Mapping
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from exumi_jax.sim.tasks.demos import wilson_interval
from exumi_jax.studies.paired_stats import compare

__all__ = ["SCRIPTED", "OUTCOME_FIELDS", "REFERENCES", "outcome_rows", "read_outcomes",
           "summarize", "table_markdown", "write_report"]  # fmt: skip

SCRIPTED = {
    "expert": "scripted expert (privileged)",
    "expert_blind": "scripted expert without the hidden state",
    "random": "random floor",
}
OUTCOME_FIELDS = ["task", "demos", "arm", "seed", "episode_seed", "success", "condition"]
REFERENCES = ("vision", "direct")  # every arm is compared with these (where the table has them)
# the frozen pretrained arms are also compared with their controls: did pretraining (rather than
# the readout) do the work, and does TPP beat the other pretraining
CONTROLS = ("random_tpp", "byol")
PRETRAINED = ("tpp_tokens", "tpp_vae", "tpp_pooled")
BASE_FIELDS = ("task", "demos", "arm", "label", "seeds", "episodes", "success_mean", "success_std",
               "seed_rates", "successes", "evaluated", "wilson_lo", "wilson_hi")  # fmt: skip
STAT_FIELDS = ("diff_pts", "lo_pts", "hi_pts", "a_only", "b_only", "mcnemar_p", "bootstrap_p")


def outcome_rows(task: str, demos: int, arm: str, seed: int, result: dict[str, Any],
                 conditions: Mapping[int, str]) -> list[dict[str, Any]]:  # fmt: skip
    """The ``outcomes.csv`` rows of one evaluation (``result``: :func:`evaluate`'s)."""
    return [
        {"task": task, "demos": demos, "arm": arm, "seed": seed, "episode_seed": int(o["seed"]),
         "success": int(bool(o["success"])), "condition": conditions.get(int(o["seed"]), "")}
        for o in result["outcomes"]
    ]  # fmt: skip


def read_outcomes(path: str | Path) -> list[dict[str, Any]]:
    """``outcomes.csv`` back as rows (the integer columns as ints)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k in ("demos", "seed", "episode_seed", "success"):
            r[k] = int(r[k])
    return rows


def _groups(outcomes: Iterable[dict[str, Any]]) -> dict[tuple, dict[tuple[int, int], int]]:
    groups: dict[tuple, dict[tuple[int, int], int]] = {}
    for o in outcomes:
        g = groups.setdefault((o["task"], int(o["demos"]), o["arm"]), {})
        g[(int(o["seed"]), int(o["episode_seed"]))] = int(o["success"])
    return groups


def summarize(outcomes: list[dict[str, Any]], wall: Mapping[tuple, float] | None = None,
              labels: Mapping[str, str] | None = None,
              resamples: int = 10_000) -> list[dict[str, Any]]:  # fmt: skip
    """The ``results.csv`` rows (see the module docstring) of ``outcomes.csv``'s rows;
    ``wall``: training seconds per (task, demos, arm); ``labels``: the arms' names in words."""
    wall, labels = wall or {}, {**SCRIPTED, **(labels or {})}
    groups = _groups(outcomes)
    conditions: dict[tuple, dict[str, list[int]]] = {}
    for o in outcomes:
        if o.get("condition"):
            key = (o["task"], int(o["demos"]), o["arm"])
            conditions.setdefault(key, {}).setdefault(o["condition"], []).append(int(o["success"]))
    rows = []
    for (task, demos, arm), g in groups.items():
        seeds = sorted({s for s, _ in g})
        rates = [float(np.mean([v for (s, _), v in g.items() if s == seed])) for seed in seeds]
        wins, n = sum(g.values()), len(g)
        lo, hi = wilson_interval(wins, n) if len(seeds) == 1 else ("", "")
        row = {
            "task": task, "demos": demos, "arm": arm, "label": labels.get(arm, arm),
            "seeds": " ".join(map(str, seeds)), "episodes": n // len(seeds),
            "success_mean": float(np.mean(rates)),
            "success_std": float(np.std(rates, ddof=1)) if len(seeds) > 1 else "",
            "seed_rates": " ".join(f"{r:.3f}" for r in rates), "successes": wins,
            "evaluated": n, "wilson_lo": lo, "wilson_hi": hi,
        }  # fmt: skip
        for c, v in sorted(conditions.get((task, demos, arm), {}).items()):
            row[f"success_{c}"] = float(np.mean(v))
        for ref in REFERENCES:
            other = groups.get((task, demos, ref))
            if arm in SCRIPTED or arm == ref or other is None:
                continue
            stats = compare(g, other, resamples=resamples)
            row.update({f"vs_{ref}_{k}": stats[k] for k in STAT_FIELDS})
        for ref in CONTROLS if arm in PRETRAINED else ():
            if (other := groups.get((task, demos, ref))) is not None:
                stats = compare(g, other, resamples=resamples)
                row.update({f"vs_{ref}_{k}": stats[k] for k in STAT_FIELDS})
        row["wall_s"] = round(float(wall.get((task, demos, arm), 0.0)), 1)
        rows.append(row)
    return rows


def _fieldnames(rows: list[dict[str, Any]]) -> list[str]:
    names = dict.fromkeys(k for r in rows for k in r)
    conds = sorted(k for k in names if k.startswith("success_") and k not in BASE_FIELDS)
    refs = [f"vs_{ref}_{k}" for ref in (*REFERENCES, *CONTROLS) for k in STAT_FIELDS
            if f"vs_{ref}_{k}" in names]  # fmt: skip
    return [*BASE_FIELDS, *conds, *refs, "wall_s"]


def commit() -> str:
    """``git rev-parse --short HEAD`` of this checkout (+ whether it has uncommitted changes)."""
    root = Path(__file__).resolve().parents[2]
    git = partial(subprocess.run, capture_output=True, text=True, timeout=10, check=True)
    try:
        sha = git(["git", "-C", str(root), "rev-parse", "--short", "HEAD"]).stdout.strip()
        dirty = git(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"])
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"`{sha}`" + (" with uncommitted changes" if dirty.stdout.strip() else "")


def machine() -> str:
    """The CPU model (``/proc/cpuinfo``, else ``lscpu``) and core count, and the accelerator
    when JAX runs on one."""
    cpu = ""
    try:
        info = Path("/proc/cpuinfo").read_text()
        cpu = next((ln.split(":", 1)[1].strip() for ln in info.splitlines()
                    if ln.lower().startswith("model name")), "")  # fmt: skip
    except OSError:
        pass
    if not cpu:
        try:
            out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
            cpu = next((ln.split(":", 1)[1].strip() for ln in out.splitlines()
                        if ln.startswith("Model name")), "")  # fmt: skip
        except (OSError, subprocess.SubprocessError):
            pass
    text = f"{cpu or platform.processor() or 'unknown CPU'}, {_cores()} cores"
    jax = sys.modules.get("jax")
    if jax is not None:
        devices = jax.devices()
        if devices and devices[0].platform != "cpu":
            text += f"; {len(devices)} x {devices[0].device_kind}"
    return text


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def command_line(argv: list[str] | None = None) -> str:
    """The command that ran: the interpreter's own arguments (``sys.orig_argv``, the
    interpreter shown as ``python``: ``python -m experiments.policy_table out=...``), else
    ``sys.argv``."""
    if argv is None:
        orig = getattr(sys, "orig_argv", None)
        argv = ["python", *orig[1:]] if orig else list(sys.argv)
    return shlex.join(argv) if argv else "unknown"


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _p(p: Any) -> str:
    return "-" if p == "" or p is None else f"{p:.3g}"


def _success(r: dict[str, Any]) -> str:
    if r["success_std"] == "":
        return f"{_pct(r['success_mean'])} %"
    return f"{_pct(r['success_mean'])} ± {_pct(r['success_std'])} %"


def _diff(r: dict[str, Any], ref: str) -> list[str]:
    if f"vs_{ref}_diff_pts" not in r:
        return ["-", "-", "-"]
    d, lo, hi = (r[f"vs_{ref}_{k}"] for k in ("diff_pts", "lo_pts", "hi_pts"))
    return [f"{d:+.1f} [{lo:+.1f}, {hi:+.1f}]", _p(r[f"vs_{ref}_mcnemar_p"]),
            _p(r[f"vs_{ref}_bootstrap_p"])]  # fmt: skip


def table_markdown(rows: list[dict[str, Any]], header: Mapping[str, str] | None = None,
                   counts: Mapping[tuple[str, str], int] | None = None) -> str:  # fmt: skip
    """``table.md`` of :func:`summarize`'s rows; ``header``: the lines above the tables
    (``Commit``, ``Machine``, ...); ``counts``: episodes per (task, condition) and seed."""
    counts = counts or {}
    lines = [f"**{k}:** {v}  " for k, v in (header or {}).items()]
    lines += ["", "# The policy table (simulation)", "",
              "Success per arm: mean ± standard deviation over the training seeds, and per seed "
              "(in seed order), on the same evaluation episodes for every arm and seed; per "
              "hidden condition pooled over the seeds. *vs vision* / *vs direct*: the paired "
              "difference in points of success with its 95 % bootstrap interval (seeds and "
              "episodes resampled), the exact McNemar p on the pooled pairs (training seed, "
              "episode seed) and the bootstrap's two-sided p."]  # fmt: skip
    learned = [r for r in rows if r["arm"] not in SCRIPTED]
    refs = [ref for ref in REFERENCES if any(r["arm"] == ref for r in learned)]
    for task, demos in dict.fromkeys((r["task"], r["demos"]) for r in learned):
        cell = [r for r in learned if r["task"] == task and r["demos"] == demos]
        conds = sorted({k[8:] for r in cell for k in r if k.startswith("success_")} -
                       {"mean", "std"})  # fmt: skip
        head = ["arm", "success", "per seed", *(_cond_head(task, c, counts) for c in conds)]
        for ref in refs:
            head += [f"vs {ref} [95 %]", "McNemar p", "bootstrap p"]
        title = f"### `{task}`, {demos} demonstrations, {cell[0]['episodes']} episodes per seed"
        lines += ["", title, "", "| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
        for r in cell:
            per_seed = " / ".join(f"{100 * float(x):.0f}" for x in r["seed_rates"].split())
            cells = [r["label"], _success(r), per_seed]
            cells += [f"{_pct(r[f'success_{c}'])} %" if f"success_{c}" in r else "-"
                      for c in conds]  # fmt: skip
            for ref in refs:
                cells += _diff(r, ref)
            lines.append("| " + " | ".join(cells) + " |")
        controls = [c for c in CONTROLS if any(f"vs_{c}_diff_pts" in r for r in cell)]
        if controls:
            head = [
                "frozen arm",
                *(h for c in controls for h in (f"vs {c} [95 %]", "McNemar p", "bootstrap p")),
            ]
            lines += ["", "Against the controls (the same episodes, paired):", "",
                      "| " + " | ".join(head) + " |", "|---" * len(head) + "|"]  # fmt: skip
            for r in cell:
                if r["arm"] in PRETRAINED:
                    cells = [r["label"], *(x for c in controls for x in _diff(r, c))]
                    lines.append("| " + " | ".join(cells) + " |")
    scripted = [r for r in rows if r["arm"] in SCRIPTED]
    if scripted:
        tasks = list(dict.fromkeys(r["task"] for r in scripted))
        lines += ["", "### scripted references (once per task)", "",
                  "| policy | " + " | ".join(f"`{t}`" for t in tasks) + " |",
                  "|---|" + "---|" * len(tasks)]  # fmt: skip
        for name, label in SCRIPTED.items():
            cells = []
            for t in tasks:
                r = next((x for x in scripted if x["task"] == t and x["arm"] == name), None)
                cells.append("-" if r is None else _scripted_cell(r))
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _cond_head(task: str, c: str, counts: Mapping[tuple[str, str], int]) -> str:
    n = counts.get((task, c))
    return f"{c.replace('_', ' ')} ({n})" if n else c.replace("_", " ")


def _scripted_cell(r: dict[str, Any]) -> str:
    text = f"{r['success_mean']:.0%}"
    if r["wilson_lo"] != "":
        text += f" [{r['wilson_lo']:.0%}-{r['wilson_hi']:.0%}]"
    conds = [(k[8:], v) for k, v in r.items()
             if k.startswith("success_") and k not in ("success_mean", "success_std")]  # fmt: skip
    if conds:
        text += " (" + ", ".join(f"{c.replace('_', ' ')} {v:.0%}" for c, v in conds) + ")"
    return text


def write_report(outcomes: list[dict[str, Any]], wall: Mapping[tuple, float], out: str | Path,
                 labels: Mapping[str, str] | None = None, wall_s: float | None = None,
                 resamples: int = 10_000,
                 commits: list[str] | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """``out/outcomes.csv``, ``out/results.csv`` and ``out/table.md``; returns the results'
    rows. ``wall_s``: this invocation's wall time; ``commits``: the commits the outcomes were
    made at, where they come from several sittings (the header's ``Commit`` then names them
    and this one)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "outcomes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=OUTCOME_FIELDS)
        w.writeheader()
        w.writerows(outcomes)
    rows = summarize(outcomes, wall, labels, resamples)
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=_fieldnames(rows), restval="")
        w.writeheader()
        w.writerows(rows)
    n_policies = sum(len(r["seeds"].split()) for r in rows if r["arm"] not in SCRIPTED)
    train_s = sum(r["wall_s"] for r in rows)
    timing = f"{train_s / 60:.1f} min of training summed over the {n_policies} policies "
    timing += "(`wall_s` in `results.csv`)"
    if wall_s is not None:
        timing += f"; this invocation {wall_s / 60:.1f} min"
    sha = commit()
    if commits:
        sha = f"{sha}; outcomes from " + ", ".join(f"`{c}`" for c in commits)
    header = {"Commit": sha, "Machine": machine(), "Command": f"`{command_line()}`",
              "Wall time": timing}  # fmt: skip
    per_seed: dict[tuple[str, str], set[int]] = {}
    for o in outcomes:
        if o.get("condition"):
            per_seed.setdefault((o["task"], o["condition"]), set()).add(int(o["episode_seed"]))
    counts = {k: len(v) for k, v in per_seed.items()}
    (out / "table.md").write_text(table_markdown(rows, header, counts))
    return rows
