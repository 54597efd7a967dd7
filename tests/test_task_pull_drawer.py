"""pull_drawer's physics: the episode's edits of the one compiled model are the physics of that
episode's drawer, and the heavy drawer's pull loads the pads to their friction limit and slips
(the probe labels). The behaviour every task shares is in tests/test_tasks.py."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import physics_env

from exumi_jax.sim.physics.objects import ObjectSpec
from exumi_jax.sim.physics.world import World
from exumi_jax.sim.tasks.base import TaskConfig, decode_action
from exumi_jax.sim.tasks.pull_drawer import DRAWER, KNOB_HALF, TRAVEL, PullDrawer, PullDrawerExpert

CFG = TaskConfig(tactile_resolution=32, rgb_resolution=32)


@pytest.fixture(scope="module")
def env():
    env = physics_env(PullDrawer, CFG)
    yield env
    env.close()


def test_the_episodes_model_edits_are_the_compiled_scenes_physics(env):
    """The knob's size, the drawer's place and load written into the one compiled model give
    what compiling that episode's drawer gives."""
    env.reset(2, load="heavy")
    expert, actions = PullDrawerExpert(env), []
    for _ in range(6):  # the slip, the 3 steps' squeeze, 2 slow pulls
        actions.append(expert(None))
        env.step(actions[-1])
    spec = ObjectSpec(
        "knob", (env.knob_radius, KNOB_HALF), xy=tuple(env.origin[:2]), mass=0.3,
        joint_friction=env.f_res, joint_damping=env.damping, travel=TRAVEL, name=DRAWER,
    )  # fmt: skip
    env.reset(2, load="heavy")  # the start pose again
    world = World()
    world.reset(0, [spec], env.tcp_pos, env.tcp_rot, env.start_width)
    for _ in range(env.settle_steps):
        world.step(env.tcp_pos, env.tcp_rot, env.width, 0.1)
    for a in actions:
        world.step(*decode_action(a[0]), 0.1)
    for a in actions:
        env.step(a)
    np.testing.assert_allclose(world.data.qpos, env.world.data.qpos, atol=1e-9)
    assert env.opened > 1e-3  # the re-gripped heavy drawer is moving


def test_the_heavy_pull_saturates_the_pads_shear_and_slips(env):
    """The expert's first step (the tug) on a light and a heavy drawer of the same scene: the
    heavy one's knob slips, its pads' shear along the pull is several times the light one's,
    and the ``sim_slip`` label says so."""
    env.reset(7, load="light")
    action = PullDrawerExpert(env)(None)
    obs = {}
    for load in ("light", "heavy"):
        env.reset(7, load=load)
        obs[load], done, info = env.step(action)
        assert not done and info["slipped"] == (load == "heavy"), info
    ft = {k: np.abs(v["sim_tangential_force"][:, 1]).sum() for k, v in obs.items()}
    assert ft["heavy"] > 3 * ft["light"], ft
    assert obs["heavy"]["sim_slip"] and not obs["light"]["sim_slip"]
