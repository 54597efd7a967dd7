"""put_ball's physics: the cup is open, the episode's edits of the one compiled model are the
physics of that episode's ball and cup, and the task records how close the ball came to the cup
and where the pads let it go. The behaviour every task shares is in tests/test_tasks.py."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import physics_env, run_episode

from exumi_jax.sim.physics.objects import CUP_FLOOR, CUP_WALL, ObjectSpec
from exumi_jax.sim.physics.world import World
from exumi_jax.sim.tasks.base import W_MAX, TaskConfig, decode_action, encode_action
from exumi_jax.sim.tasks.put_ball import BALL, BALL_MU, CUP, CUP_H, CUP_R, PutBall, PutBallExpert

CFG = TaskConfig(tactile_resolution=32, rgb_resolution=32)


@pytest.fixture(scope="module")
def env():
    env = physics_env(PutBall, CFG)
    yield env
    env.close()


def test_the_cup_is_open_with_a_floor_and_a_wall():
    """Heights under vertical rays (MuJoCo's ray casts) across the cup."""
    import mujoco  # here: after the tasks' imports have chosen its OpenGL

    cup = ObjectSpec("cup", (CUP_R, CUP_H / 2), xy=(0.2, 0.0), name="cup")
    world = World()
    world.reset(0, [cup], tcp_pos=(0.0, 0.3, 0.2))  # the gripper out of the way
    geom = np.zeros(1, np.int32)

    def height(x, y):
        start = np.array([x, y, 0.5])
        return 0.5 - mujoco.mj_ray(world.model, world.data, start, np.array([0.0, 0, -1]),
                                   None, 1, -1, geom)  # fmt: skip

    for inside in (0.0, 0.03):  # the cup's floor
        assert height(0.2 + inside, 0.0) == pytest.approx(CUP_FLOOR)
    assert height(0.2 + CUP_R + CUP_WALL / 2, 0.0) == pytest.approx(CUP_H)
    assert height(0.2 + CUP_R + 2 * CUP_WALL, 0.0) == pytest.approx(0.0, abs=1e-9)  # the table


def test_the_balls_episode_edits_are_the_compiled_scenes_physics(env):
    """The ball's size, mass and softness and the cup's place written into the one compiled
    model give what compiling that episode's ball and cup gives."""
    env.reset(2, softness="soft")
    expert, actions = PutBallExpert(env), []
    for _ in range(8):  # the squeeze and the start of the lift
        actions.append(expert(None))
        env.step(actions[-1])
    r = env.ball_radius
    objects = [
        ObjectSpec("sphere", (r,), xy=tuple(env.ball_start[:2]), mass=env.ball_mass,
                   compliance=env.compliance, pad_friction=BALL_MU, name=BALL),
        ObjectSpec("cup", (CUP_R, CUP_H / 2), xy=tuple(env.cup_pos[:2]), name=CUP),
    ]  # fmt: skip
    env.reset(2, softness="soft")
    world = World()
    world.reset(0, objects, env.tcp_pos, env.tcp_rot, env.start_width)
    for _ in range(env.settle_steps):
        world.step(env.tcp_pos, env.tcp_rot, env.width, 0.1)
    for a in actions:
        world.step(*decode_action(a[0]), 0.1)
        env.step(a)
    np.testing.assert_allclose(world.data.qpos, env.world.data.qpos, atol=1e-9)
    assert env.ball_pos()[2] > r + 0.01 and env.held  # lifted: the expert's squeeze holds it


def test_it_records_how_close_the_ball_came_and_where_it_was_let_go(env):
    env.reset(5)
    start = float(np.linalg.norm(env.ball_pos()[:2] - env.cup_pos[:2]))
    info = env.info()
    # the closest is kept from the reset's settling on (the ball still moves by microns then)
    assert info["closest_to_cup_m"] == pytest.approx(start, abs=1e-5)
    assert info["let_go_height_m"] is None
    info = run_episode(env, PutBallExpert(env), 5)
    assert info["success"] and info["in_cup"] and not info["slipped"], info
    # let go over the cup: at the end of that control step it is falling into it
    assert info["closest_to_cup_m"] < 0.005 and info["let_go_height_m"] > CUP_H / 2, info
    env.reset(5)  # opening at once: let go on the table, where it lay, far from the cup
    _, done, info = env.step(encode_action(env.tcp_pos, env.tcp_rot, W_MAX))
    assert done and not info["success"] and info["reason"] == "dropped outside the cup", info
    assert info["closest_to_cup_m"] == pytest.approx(start, abs=1e-3)
    assert info["let_go_height_m"] == pytest.approx(0.0, abs=2e-3)
