"""The simulated tactile tasks: experts succeed, the random floor fails, touch carries the hidden
condition that the camera does not, and resets are deterministic."""

from __future__ import annotations

import numpy as np
import pytest

from exumi_jax.sim.tasks import TASKS, TaskConfig, make_expert, make_task
from exumi_jax.sim.tasks.base import decode_action, encode_action
from exumi_jax.sim.tasks.rollout import RandomController, episode_arrays, rollout, save_gif

SEEDS = range(20)


@pytest.fixture(scope="module", params=sorted(TASKS))
def env(request):
    return make_task(request.param, TaskConfig(tactile_resolution=32, rgb_resolution=32))


def _rate(env, controller) -> float:
    return float(np.mean([rollout(env, controller, s)[0].success for s in SEEDS]))


def test_expert_succeeds_and_random_floor_fails(env):
    expert = _rate(env, make_expert(env))
    random = _rate(env, RandomController(env))
    assert expert >= 0.9, f"{env.name}: expert {expert:.0%} of {len(SEEDS)} seeds"
    assert random <= 0.2, f"{env.name}: random {random:.0%}"


def test_blind_expert_fails_where_touch_matters(env):
    # the same script without the hidden condition: what touch is worth on this task
    blind = _rate(env, make_expert(env, blind=True))
    assert blind <= 0.6, f"{env.name}: the blind expert already succeeds {blind:.0%}"


def _gap(a: dict, b: dict, key: str) -> float:
    return float(np.abs(a[key].astype(np.float64) - b[key].astype(np.float64)).mean())


def test_touch_sees_the_hidden_condition_and_the_camera_does_not(env):
    """Reset into each of the two hidden conditions (same seed, so the same noise draws), then
    take the first expert action of the first condition in both: on the pads the conditions
    differ far beyond sensor noise, on the camera by less than its noise."""
    (_, first), (_, second) = env.conditions.items()
    env.reset(7, **first)
    action = make_expert(env)(None)
    obs = {}
    for name, cond in env.conditions.items():
        at_reset = env.reset(7, **cond)
        obs[name] = (at_reset, env.step(action)[0])
    env.reset(7, **first)
    env.noise = np.random.default_rng(123)  # the same scene with other noise: the noise level
    noise = _gap(obs[next(iter(env.conditions))][0], env._observe(), "camera0_rgb")
    (a0, a1), (b0, b1) = obs.values()
    tactile = max(_gap(a0, b0, "tactile_combined"), _gap(a1, b1, "tactile_combined"))
    rgb = max(_gap(a0, b0, "camera0_rgb"), _gap(a1, b1, "camera0_rgb"))
    assert tactile > 5 * noise, (env.name, tactile, noise)
    assert rgb < noise, (env.name, rgb, noise)


def test_reset_is_deterministic_and_episodes_record(env, tmp_path):
    a = env.reset(3)
    b = env.reset(3)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert not np.array_equal(env.reset(4)["camera0_rgb"], a["camera0_rgb"])
    outcome, frames = rollout(env, make_expert(env), 3, record=True)
    assert len(frames) == outcome.steps + 1
    ep = episode_arrays(frames)
    assert ep["camera0_rgb"].shape == (len(frames), 32, 32, 3)
    assert ep["tactile_combined"].dtype == np.uint8
    # consecutive recorded poses are the actions the expert took (the TCP tracks its targets)
    rerun, _ = rollout(env, make_expert(env), 3)
    assert rerun.to_dict() == outcome.to_dict()
    assert save_gif(frames[:3], tmp_path / "a.gif").stat().st_size > 0


def test_step_errors_are_clear():
    env = make_task("peg_in_hole")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(10))
    env.reset(0)
    with pytest.raises(ValueError, match=r"\(10,\)"):
        env.step(np.zeros(9))
    with pytest.raises(ValueError, match="hidden condition"):
        env.reset(0, load="heavy")
    with pytest.raises(ValueError, match="unknown task"):
        make_task("open_bottle")
    pos, rot, width = decode_action(encode_action(env.tcp_pos, env.tcp_rot, env.width))
    np.testing.assert_allclose(rot, env.tcp_rot, atol=1e-6)
    obs, done, info = env.step(env.current_action())  # holding still changes nothing
    np.testing.assert_allclose(obs["robot0_eef_pos"], env.tcp_pos, atol=1e-6)
    assert not done and info["steps"] == 1


def test_put_ball_let_go_just_above_the_table_lands_and_high_up_falls():
    env = make_task("put_ball", TaskConfig(tactile_resolution=32, rgb_resolution=32))
    for lift, lands in ((0.005, True), (0.04, False)):
        env.reset(3, dz=0.0)
        r = env.ball.half_width
        pos = env.tcp_pos.copy()
        pos[2] += r + lift - env.ball_pos[2]  # the ball's bottom `lift` above the table
        width = env.width
        for _ in range(3):
            env.step(encode_action(pos, env.tcp_rot, width)[None])
        assert abs(env.ball_pos[2] - (r + lift)) < 2e-3 and env.held
        _, done, info = env.step(encode_action(pos, env.tcp_rot, 0.1)[None])
        if lands:
            assert not done and not env.held and abs(env.ball_pos[2] - r) < 1e-9
        else:
            assert done and not info["success"] and info["reason"] == "dropped outside the cup"


def test_peg_aim_error_is_the_tips_distance_from_the_axis_at_the_plate():
    """The expert aims the peg (error ~0); the blind script aims the TCP, so its peg meets the
    plate its grasp offset off the axis (up to the start's 1 mm jitter)."""
    from exumi_jax.sim.tasks.peg_in_hole import START_JITTER

    env = make_task("peg_in_hole", TaskConfig(tactile_resolution=32, rgb_resolution=32))
    for seed in range(4):
        out, _ = rollout(env, make_expert(env), seed)
        assert out.final["aim_error_m"] < 5e-4, out
        env.reset(seed)
        assert env.info()["aim_error_m"] is None  # not down at the plate yet
        offset = env.offset
        out, _ = rollout(env, make_expert(env, blind=True), seed)
        assert abs(out.final["aim_error_m"] - abs(offset)) <= START_JITTER + 5e-4, (out, offset)


def test_put_ball_records_how_close_the_ball_came_and_where_it_was_let_go():
    env = make_task("put_ball", TaskConfig(tactile_resolution=32, rgb_resolution=32))
    env.reset(5)
    start = np.linalg.norm(env.ball_pos[:2] - env.cup_pos[:2])
    info = env.info()
    assert info["closest_to_cup_m"] == pytest.approx(start) and info["let_go_height_m"] is None
    out, _ = rollout(env, make_expert(env), 5)
    assert out.success and out.final["closest_to_cup_m"] < 0.01
    assert out.final["let_go_height_m"] is not None
    env.reset(5, dz=0.0)  # opening at once, where it was lifted: let go ~2 cm up, not at the cup
    _, _, info = env.step(encode_action(env.tcp_pos, env.tcp_rot, 0.1)[None])
    assert info["closest_to_cup_m"] == pytest.approx(start, abs=1e-6)
    assert info["let_go_height_m"] == pytest.approx(env.tcp_pos[2] - env.ball.half_width, abs=2e-3)


@pytest.mark.parametrize("task, attr", [("peg_in_hole", "offset"), ("put_ball", "dz")])
def test_the_hidden_offset_is_linear_in_the_tactile_pixels_not_the_camera(task, attr):
    """A ridge regression on the raw pixels at reset: the pads give the hidden offset almost
    exactly, the camera does not (what a policy's touch encoder has to keep)."""
    env = make_task(task, TaskConfig(tactile_resolution=32, rgb_resolution=32))
    obs, y = {"tactile_combined": [], "camera0_rgb": []}, []
    for seed in range(160):
        o = env.reset(10_000 + seed)
        for k in obs:
            obs[k].append(o[k].astype(np.float64).ravel() / 255.0)
        y.append(getattr(env, attr))
    y = np.asarray(y)
    r2 = {}
    for k, rows in obs.items():
        x = np.asarray(rows)
        x = x - x[:120].mean(0)
        w = np.linalg.solve(
            x[:120].T @ x[:120] + 1.0 * np.eye(x.shape[1]), x[:120].T @ (y[:120] - y[:120].mean())
        )
        pred = x[120:] @ w + y[:120].mean()
        r2[k] = 1.0 - np.mean((pred - y[120:]) ** 2) / np.var(y[120:])
    assert r2["tactile_combined"] > 0.9 and r2["camera0_rgb"] < 0.3, (task, r2)
