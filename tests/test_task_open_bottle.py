"""open_bottle's physics: a twist is a couple on the grasp (opposite shear on the two pads,
signed by the turn) that the cap's friction resists up to the grip's limit, and a tight cap
slides the light grip round it (the probe labels). The behaviour every task shares is in
tests/test_tasks.py."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import physics_env

from exumi_jax.sim.physics.scene import PAD_FRICTION
from exumi_jax.sim.scene import tcp_rotation
from exumi_jax.sim.tasks.base import TaskConfig, encode_action
from exumi_jax.sim.tasks.open_bottle import CAPS, OpenBottle, OpenBottleExpert

CFG = TaskConfig(tactile_resolution=32, rgb_resolution=32)


@pytest.fixture(scope="module")
def env():
    env = physics_env(OpenBottle, CFG)
    yield env
    env.close()


@pytest.mark.parametrize("cap", ["tight", "loose"])
@pytest.mark.parametrize("turn", [0.05, -0.05])
def test_a_twist_shears_the_two_pads_opposite_ways_signed_by_the_turn(env, cap, turn):
    """The cap's friction torque is a couple on the grasp: opposite v-forces and v-shear on the
    two pads whose sign follows the turn's (not a torque or twist about each pad's normal)."""
    obs = env.reset(2, cap=cap)
    rest = obs["sim_tangential_force"][:, 1]
    yaw = np.arctan2(env.tcp_rot[1, 0], env.tcp_rot[0, 0])
    obs, _, _ = env.step(encode_action(env.tcp_pos, tcp_rotation(yaw + turn, 0.0), env.width))
    fv = obs["sim_tangential_force"][:, 1]  # (left, right), N along the pads' v
    s = np.sign(turn)
    assert s * fv[1] > 0.5 and s * fv[0] < -0.5 and np.all(np.abs(rest) < 0.2), (rest, fv)
    assert abs(fv[0] + fv[1]) < 0.05 * abs(fv[1])  # a couple: no net force on the cap
    left, right = env.pads
    assert s * right.state.shear_mm[1] > 0 > s * left.state.shear_mm[1]
    for k, pad in enumerate(env.pads):
        assert abs(pad.torque_nmm) < 0.01 * abs(fv[k]) * env.cap_radius * 1e3
        assert abs(pad.state.twist_rad) < 1e-3
    couple = (fv[1] - fv[0]) * env.cap_radius  # N m about the bottle's axis
    friction = CAPS[cap][0]
    if cap == "tight":  # the light grip's limit, below the cap's friction: it slides round
        limit = PAD_FRICTION * obs["sim_normal_force"].sum() * env.cap_radius
        assert abs(s * couple - limit) < 0.03 * limit and limit < friction and env.slipped
        assert abs(env.turned) < 0.01
    else:  # the cap's friction, and the cap turns with the grip
        assert friction < s * couple < 1.6 * friction and not env.slipped
        assert abs(env.turned - turn) < 0.015, env.turned


def test_the_tight_cap_saturates_the_pads_shear_and_slips(env):
    """The expert's feel and first turn step on a loose and a tight cap of the same scene: the
    tight one slides the grip round it, its pads' shear along v is several times the loose
    one's, and the ``sim_slip`` label says so."""
    env.reset(7, cap="loose")
    expert = OpenBottleExpert(env)
    actions = [expert(None)]
    env.step(actions[0])
    actions.append(expert(None))
    last = {}
    for cap in ("loose", "tight"):
        env.reset(7, cap=cap)
        for a in actions:
            last[cap], done, info = env.step(a)
        assert not done and info["slipped"] == (cap == "tight"), info
    fv = {k: np.abs(v["sim_tangential_force"][:, 1]).sum() for k, v in last.items()}
    assert fv["tight"] > 4 * fv["loose"], fv
    assert last["tight"]["sim_slip"] and not last["loose"]["sim_slip"]
