"""Closed-loop tactile tasks on the synthetic world (see :mod:`exumi_jax.sim.tasks.base`).

``TASKS`` maps a task name to ``(environment class, expert class)``; :func:`make_task` builds an
environment and :func:`make_expert` its scripted expert.
"""

from __future__ import annotations

from exumi_jax.sim.tasks.base import TaskConfig, TaskEnv
from exumi_jax.sim.tasks.peg_in_hole import PegInHole, PegInHoleExpert
from exumi_jax.sim.tasks.pull_drawer import PullDrawer, PullDrawerExpert
from exumi_jax.sim.tasks.put_ball import PutBall, PutBallExpert

__all__ = ["TASKS", "TaskConfig", "TaskEnv", "make_task", "make_expert"]

TASKS = {
    "pull_drawer": (PullDrawer, PullDrawerExpert),
    "peg_in_hole": (PegInHole, PegInHoleExpert),
    "put_ball": (PutBall, PutBallExpert),
}


def _check(name: str) -> None:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; expected one of {sorted(TASKS)}")


def make_task(name: str, cfg: TaskConfig | None = None) -> TaskEnv:
    """The environment of task ``name``."""
    _check(name)
    return TASKS[name][0](cfg)


def make_expert(env: TaskEnv, blind: bool = False):
    """The scripted expert of ``env``'s task (privileged state); ``blind`` ignores the hidden
    condition (the best a script without touch does)."""
    _check(env.name)
    return TASKS[env.name][1](env, blind=blind)
