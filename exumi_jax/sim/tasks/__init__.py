"""Closed-loop tactile tasks on the MuJoCo world (the interface: :mod:`exumi_jax.sim.tasks.base`;
the world under it: :mod:`exumi_jax.sim.tasks.physics_env`).

``TASKS`` maps a task name to ``(environment class, expert class)``; :func:`make_task` builds an
environment and :func:`make_expert` its scripted expert. Each task's module describes its scene,
its hidden condition and its expert:

| task | hidden condition (felt by the pads, not seen by the camera) | success |
|---|---|---|
| ``pull_drawer`` | the drawer's load, light or heavy | opened >= 6 cm |
| ``peg_in_hole`` | the held peg's offset along the pads, +- 8 mm | the tip 15 mm into the hole |
| ``put_ball`` | the ball's softness, firm or soft | let go, the ball lands in the cup |
| ``open_bottle`` | the cap's friction, loose or tight | the cap turned one full turn |
"""

from __future__ import annotations

from exumi_jax.sim.tasks.base import TaskConfig, TaskEnv
from exumi_jax.sim.tasks.open_bottle import OpenBottle, OpenBottleExpert
from exumi_jax.sim.tasks.peg_in_hole import PegInHole, PegInHoleExpert
from exumi_jax.sim.tasks.pull_drawer import PullDrawer, PullDrawerExpert
from exumi_jax.sim.tasks.put_ball import PutBall, PutBallExpert

WORLD = "mujoco"  # the simulator the tasks run on (recorded with every policy-table outcome)

__all__ = ["TASKS", "WORLD", "TaskConfig", "TaskEnv", "make_task", "make_expert"]

TASKS = {
    "pull_drawer": (PullDrawer, PullDrawerExpert),
    "peg_in_hole": (PegInHole, PegInHoleExpert),
    "put_ball": (PutBall, PutBallExpert),
    "open_bottle": (OpenBottle, OpenBottleExpert),
}


def _check(name: str) -> None:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; expected one of {sorted(TASKS)}")


def make_task(name: str, cfg: TaskConfig | None = None, camera: str = "scene") -> TaskEnv:
    """The environment of task ``name``; ``camera="mujoco"`` renders the wrist camera with
    MuJoCo's OpenGL instead of the play data's projective camera (see
    :mod:`exumi_jax.sim.tasks.physics_env`)."""
    _check(name)
    return TASKS[name][0](cfg, camera=camera)


def make_expert(env: TaskEnv, blind: bool = False):
    """The scripted expert of ``env``'s task (privileged state); ``blind`` ignores the hidden
    condition (the best a script without touch does)."""
    _check(env.name)
    return TASKS[env.name][1](env, blind=blind)
