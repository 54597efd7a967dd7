"""peg_in_hole's physics: the plate's hole is a bore under a 45 degree chamfer, the held peg's
offset is linear in the tactile pixels and not in the camera's, and the expert inserts at any
offset while the blind script gets in only within the chamfer and play. The behaviour every
task shares is in tests/test_tasks.py."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import physics_env, run_episode

from exumi_jax.sim.physics.objects import ObjectSpec
from exumi_jax.sim.physics.world import World
from exumi_jax.sim.tasks.base import TaskConfig
from exumi_jax.sim.tasks.peg_in_hole import (
    CHAMFER,
    CLEARANCE,
    HOLE_DEPTH,
    PEG_R,
    PLATE_TOP,
    PegInHole,
    PegInHoleExpert,
)

CFG = TaskConfig(tactile_resolution=32, rgb_resolution=32)


@pytest.fixture(scope="module")
def env():
    env = physics_env(PegInHole, CFG)
    yield env
    env.close()


def test_the_plates_hole_is_a_bore_under_a_45_degree_chamfer():
    """Heights under vertical rays (MuJoCo's ray casts) across the hole."""
    import mujoco  # here: after the tasks' imports have chosen its OpenGL

    r, c, depth, top = PEG_R + CLEARANCE, CHAMFER, HOLE_DEPTH, PLATE_TOP
    plate = ObjectSpec("plate", (0.06, top / 2, r, depth), chamfer=c, name="plate")
    world = World()
    world.reset(0, [plate], tcp_pos=(0.0, 0.3, 0.2))  # the gripper out of the way
    geom = np.zeros(1, np.int32)

    def height(x, y):
        start = np.array([x, y, 0.5])
        return 0.5 - mujoco.mj_ray(world.model, world.data, start, np.array([0.0, 0, -1]),
                                   None, 1, -1, geom)  # fmt: skip

    for phi in np.linspace(0, np.pi / 4, 4):  # a face's middle to a corner of the octagon
        e = np.array([np.cos(phi), np.sin(phi)])
        assert height(*(0.5 * r * e)) == pytest.approx(top - depth)  # the floor
        for a in (0.25, 0.5, 0.75):  # on the slope: 45 degrees, from r + c at the top
            x = (r + a * c) / np.cos((phi + np.pi / 8) % (np.pi / 4) - np.pi / 8)
            assert height(*(x * e)) == pytest.approx(top - (1 - a) * c, abs=1e-6)
        assert height(*(0.02 * e)) == pytest.approx(top)


def test_the_peg_offset_is_linear_in_the_tactile_pixels_not_the_camera(env):
    """A ridge regression on the raw pixels at reset: the pads give the offset almost exactly,
    the camera nothing (the held peg is not drawn)."""
    obs, y = {"tactile_combined": [], "camera0_rgb": []}, []
    for seed in range(100):
        o = env.reset(10_000 + seed)
        for k in obs:
            obs[k].append(o[k].astype(np.float64).ravel() / 255.0)
        y.append(env.offset)
    y, n = np.asarray(y), 75
    r2 = {}
    for k, rows in obs.items():
        x = np.asarray(rows)
        x = x - x[:n].mean(0)
        # ridge (lambda 1) in its dual form: an n x n solve instead of pixels x pixels
        w = x[:n].T @ np.linalg.solve(x[:n] @ x[:n].T + np.eye(n), y[:n] - y[:n].mean())
        pred = x[n:] @ w + y[:n].mean()
        r2[k] = 1.0 - np.mean((pred - y[n:]) ** 2) / np.var(y[n:])
    assert r2["tactile_combined"] > 0.9 and r2["camera0_rgb"] < 0.3, r2


@pytest.mark.parametrize("offset", [-0.0065, -0.002, 0.002, 0.0065])
def test_the_expert_inserts_and_the_blind_script_only_within_the_chamfer(env, offset):
    within = abs(offset) < CHAMFER + CLEARANCE  # the slope guides it in
    for blind in (False, True):
        info = run_episode(env, PegInHoleExpert(env, blind=blind), 1, offset=offset)
        assert info["success"] == (not blind or within), (blind, info)
        # the expert aims the peg, the blind script the TCP: its tip meets the plate off axis
        if blind:
            assert abs(info["aim_error_m"] - abs(offset)) < 1.5e-3, info
        else:
            assert info["aim_error_m"] < 5e-4, info
        if blind and not within:
            assert info["pushed"] and info["reason"] == "time out" and info["inserted_m"] < 2e-3
