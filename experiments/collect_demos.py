"""Scripted-expert demonstrations of a simulated tactile task, written as a dataset.

    python -m experiments.collect_demos task=NAME episodes=150 out=P

``NAME`` is a registered task (a key of :data:`exumi_jax.sim.tasks.TASKS`). Writes a store with the schema of every dataset (``camera0_rgb``, ``tactile_combined``, poses,
width, ``timestamp`` at 10 Hz, ``sim_*`` labels) holding only the expert's successful episodes;
its attributes list every seed tried and why a failure was left out. See
:mod:`exumi_jax.sim.tasks.demos`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from exumi_jax.cli import hydra_entry_point
from exumi_jax.sim.tasks import TASKS, TaskConfig
from exumi_jax.sim.tasks.demos import collect_demos


@dataclass
class CollectDemosConfig:
    """``task`` (one of ``TASKS``), ``episodes`` (successful demonstrations), ``out`` (a new store;
    empty = ``data/demos_<task>.zarr``), ``seed`` (the first episode's seed), ``env`` (the
    renderer's resolutions and the control rate)."""

    task: str = "???"
    episodes: int = 150
    out: str = ""
    seed: int = 0
    env: TaskConfig = field(default_factory=TaskConfig)
    overwrite: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {sorted(TASKS)}, got {self.task!r}")
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        self.out = self.out or f"data/demos_{self.task}.zarr"


def run(cfg: CollectDemosConfig) -> dict:
    s = collect_demos(
        cfg.task, cfg.out, cfg.episodes, cfg.seed, cfg.env, cfg.overwrite, cfg.progress
    )
    print(f"wrote {s['path']}: {s['episodes']} demonstrations of {s['task']}, {s['frames']} frames")
    print(
        f"  expert succeeded on {s['episodes']} of {s['seeds_tried']} seeds "
        f"({s['expert_success_rate']:.0%}); left out: "
        + (", ".join(f"seed {f['seed']} ({f['reason']})" for f in s["left_out"]) or "none")
    )
    return s


main = hydra_entry_point("collect_demos", CollectDemosConfig, run, code=2)

if __name__ == "__main__":
    main()
