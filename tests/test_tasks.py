"""Every registered task (``TASKS``): experts succeed, the random floor fails, the blind script
is reported, touch carries the hidden condition that the camera does not, the observations
have the dataset schema, resets are deterministic and episodes record, contact comes and goes
with the grip, misuse is refused clearly, and demonstrations record the MuJoCo catalogue and a
task config that reads back (one of other tasks is refused). What is particular to one task's
physics is in ``tests/test_task_<name>.py``."""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pytest
from helpers import physics_env

from exumi_jax.data.store import open_dataset
from exumi_jax.sim.physics.objects import OBJECT_KINDS
from exumi_jax.sim.tasks import TASKS, TaskConfig, make_expert, make_task
from exumi_jax.sim.tasks.base import OBS_KEYS, W_MAX, decode_action, encode_action
from exumi_jax.sim.tasks.demos import collect_demos
from exumi_jax.sim.tasks.open_bottle import TARGET_RAD
from exumi_jax.sim.tasks.rollout import RandomController, episode_arrays, rollout, save_gif

CFG = TaskConfig(tactile_resolution=32, rgb_resolution=32)
SEEDS = range(20)
# the task's privileged state (info beyond success, reason, steps): what experts, the policy
# table and analysis read
PRIVILEGED = {
    "pull_drawer": {"load", "opened_m", "slipped"},
    "peg_in_hole": {"offset_m", "inserted_m", "pushed", "aim_error_m"},
    "put_ball": {
        "softness",
        "compliance",
        "dz_m",
        "in_cup",
        "closest_to_cup_m",
        "let_go_height_m",
        "slipped",
    },
    "open_bottle": {"cap", "turned_rad", "slipped"},
}
MANIPULATED = {"pull_drawer": "knob", "peg_in_hole": "cylinder", "put_ball": "sphere",
               "open_bottle": "cap"}  # fmt: skip
# the categorical hidden conditions: (privileged key, the value that needs touch, how the blind
# script fails it, (a progress key, below which its failures stay))
HARD = {
    "pull_drawer": ("load", "heavy", "slipped off the knob", ("opened_m", 0.01)),
    "put_ball": ("softness", "soft", "slipped out of the grasp", ("let_go_height_m", 0.005)),
    "open_bottle": ("cap", "tight", "time out", ("turned_rad", 0.1 * TARGET_RAD)),
}
# the expert's control steps after which the pads tell the conditions apart and the camera not
# yet (open_bottle: the feel and the first step of the turn)
FEEL_STEPS = {"open_bottle": 2}
# how letting go ends the episode (open_bottle's does not: the expert lets go every stroke)
LET_GO = {"pull_drawer": "let go of the knob", "peg_in_hole": "dropped the peg outside the hole",
          "put_ball": "dropped outside the cup"}  # fmt: skip


@pytest.fixture(scope="module", params=sorted(TASKS))
def env(request):
    env = physics_env(TASKS[request.param][0], CFG)
    yield env
    env.close()


def _gap(a: dict, b: dict, key: str) -> float:
    return float(np.abs(a[key].astype(np.float64) - b[key].astype(np.float64)).mean())


def test_the_four_tasks_are_registered():
    assert sorted(TASKS) == ["open_bottle", "peg_in_hole", "pull_drawer", "put_ball"]
    with pytest.raises(ValueError, match="unknown task 'nope'"):
        make_task("nope")


def test_experts_succeed_random_fails_and_the_blind_script_fails_where_touch_matters(env):
    """20 seeds each: the expert >= 90 %, the random floor <= 5 %, the blind script (the
    expert without the hidden condition) reported, and where the condition is categorical it
    fails exactly the episodes of the condition that needs touch, the way the task says."""
    out = {}
    for name, ctl in (("expert", make_expert(env)), ("blind", make_expert(env, blind=True)),
                      ("random", RandomController(env))):  # fmt: skip
        out[name] = [rollout(env, ctl, s)[0] for s in SEEDS]
    rates = {k: float(np.mean([o.success for o in v])) for k, v in out.items()}
    print(
        f"{env.name} on {len(SEEDS)} seeds: " + ", ".join(f"{k} {v:.0%}" for k, v in rates.items())
    )
    assert rates["expert"] >= 0.9, (env.name, rates)
    assert rates["random"] <= 0.05, (env.name, rates)
    assert rates["blind"] <= rates["expert"] - 0.2, (env.name, rates)  # what touch is worth
    if env.name not in HARD:  # peg_in_hole's offset is continuous: test_task_peg_in_hole.py
        return
    key, hard, why, (progress, below) = HARD[env.name]
    for expert, blind in zip(out["expert"], out["blind"], strict=True):
        needs_touch = blind.final[key] == hard
        assert expert.final[key] == blind.final[key]  # the same seed, the same condition
        assert expert.success and (needs_touch or not expert.final["slipped"]), expert
        assert blind.success != needs_touch and blind.final["slipped"] == needs_touch, blind
        if needs_touch:
            assert blind.reason == why and blind.final[progress] < below, blind
    assert 0 < sum(o.final[key] == hard for o in out["blind"]) < len(SEEDS)  # both drawn


def test_touch_sees_the_hidden_condition_and_the_camera_does_not(env):
    """Reset into each of the two hidden conditions (same seed: the same scene and noise draws)
    and replay the expert's first actions of the first condition in both: on the pads the
    conditions differ far beyond the sensor noise, on the camera by less than its noise in
    every frame."""
    (_, first), (_, second) = env.conditions.items()
    env.reset(7, **first)
    script, actions = make_expert(env), []
    for _ in range(FEEL_STEPS.get(env.name, 1)):
        actions.append(script(None))
        env.step(actions[-1])
    obs = []
    for cond in (first, second):
        frames = [env.reset(7, **cond)]
        frames += [env.step(a)[0] for a in actions]
        assert not env.done, (env.name, env.info())
        obs.append(frames)
    env.reset(7, **first)
    env.noise = np.random.default_rng(123)  # the same scene with other noise: the noise level
    other = env._observe()
    noise = _gap(obs[0][0], other, "camera0_rgb")
    tactile_noise = _gap(obs[0][0], other, "tactile_combined")
    pairs = list(zip(*obs, strict=True))
    tactile = max(_gap(a, b, "tactile_combined") for a, b in pairs)
    rgb = max(_gap(a, b, "camera0_rgb") for a, b in pairs)
    print(f"{env.name}: tactile {tactile:.2f} (noise {tactile_noise:.2f}), "
          f"camera {rgb:.3f} (noise {noise:.2f})")  # fmt: skip
    assert tactile > 5 * noise and tactile > 5 * tactile_noise, (tactile, noise, tactile_noise)
    assert rgb < noise, (env.name, rgb, noise)


def test_observations_have_the_dataset_schema_and_info_the_privileged_state(env):
    r = CFG.rgb_resolution
    want = {
        "camera0_rgb": ((r, r, 3), np.uint8),
        "tactile_combined": ((CFG.tactile_resolution, CFG.tactile_resolution, 3), np.uint8),
        "robot0_eef_pos": ((3,), np.float32),
        "robot0_eef_rot_axis_angle": ((3,), np.float32),
        "robot0_gripper_width": ((1,), np.float32),
        "sim_normal_force": ((2,), np.float32),
        "sim_tangential_force": ((2, 2), np.float32),
        "sim_contact_center": ((2, 2), np.float32),
        "sim_slip": ((), np.bool_),
        "sim_object_id": ((), np.int32),
        "sim_active": ((), np.bool_),
    }
    assert set(OBS_KEYS) <= set(want)
    for obs in (env.reset(1), env.step(env.current_action())[0]):
        assert {k: (v.shape, v.dtype) for k, v in obs.items()} == want
        assert OBJECT_KINDS[int(obs["sim_object_id"])] == MANIPULATED[env.name]
    assert set(env.info()) == {"success", "reason", "steps"} | PRIVILEGED[env.name]


def test_the_same_seed_gives_the_same_bytes_and_episodes_record(env, tmp_path):
    def run(seed):
        frames = [env.reset(seed)]
        expert = make_expert(env)
        for _ in range(4):
            frames.append(env.step(expert(None))[0])
        return frames, env.world.state_bytes()

    first, state = run(3)
    run(4)  # another scene and condition in between: nothing of it may carry over
    again, state_again = run(3)
    assert state_again == state
    for a, b in zip(first, again, strict=True):
        for k in a:
            assert a[k].tobytes() == b[k].tobytes(), k
    assert not np.array_equal(env.reset(4)["camera0_rgb"], first[0]["camera0_rgb"])
    outcome, frames = rollout(env, make_expert(env), 3, record=True)
    assert outcome.success and len(frames) == outcome.steps + 1
    ep = episode_arrays(frames)
    assert ep["camera0_rgb"].shape == (len(frames), 32, 32, 3)
    assert ep["tactile_combined"].dtype == np.uint8
    unseen = rollout(env, make_expert(env), 3)[0]  # the expert reads no frame: none rendered
    assert json.dumps(unseen.to_dict(), sort_keys=True) == json.dumps(
        outcome.to_dict(), sort_keys=True
    )
    assert save_gif(frames[:3], tmp_path / "a.gif").stat().st_size > 0


def test_contact_starts_when_the_gripper_closes_and_ends_when_it_opens(env):
    env.settle_steps = 0  # the reset leaves the gripper open around the object
    hidden = {"softness": "firm"} if env.name == "put_ball" else {}
    try:
        obs = env.reset(5, **hidden)
        assert not obs["sim_active"] and np.all(obs["sim_normal_force"] == 0)
        assert np.all(obs["sim_contact_center"] == -1) and not env.held
        # close to the expert's grasp (a ball's start squeeze is below the pads' "active")
        closed, done, _ = env.step(make_expert(env)(None))
        assert not done and env.held and closed["sim_active"]
        assert np.all(closed["sim_normal_force"] > 1.0)
        assert np.all((closed["sim_contact_center"] > 0) & (closed["sim_contact_center"] < 1))
        opened, done, info = env.step(encode_action(env.tcp_pos, env.tcp_rot, W_MAX))
        assert not opened["sim_active"] and np.all(opened["sim_normal_force"] == 0)
        assert _gap(closed, opened, "tactile_combined") > 3 * _gap(obs, opened, "tactile_combined")
        if env.name in LET_GO:
            assert done and not info["success"] and info["reason"] == LET_GO[env.name], info
        else:
            assert not done, info
    finally:
        env.settle_steps = type(env).settle_steps


def test_unknown_hidden_conditions_are_refused(env):
    with pytest.raises(ValueError, match="hidden condition"):
        env.reset(0, bogus=1)
    (key, value), *_ = next(iter(env.conditions.values())).items()
    if isinstance(value, str):  # a categorical condition: an unknown value too
        with pytest.raises(ValueError, match="hidden condition"):
            env.reset(0, **{key: "bogus"})


def test_step_errors_are_clear_and_episodes_time_out():
    cfg = TaskConfig(tactile_resolution=32, rgb_resolution=32, max_steps=3)
    env = TASKS["peg_in_hole"][0](cfg, camera="scene")  # the camera plays no part here
    try:
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros(10))
        env.reset(0)
        with pytest.raises(ValueError, match=r"\(10,\)"):
            env.step(np.zeros(9))
        pos, rot, width = decode_action(env.current_action())
        np.testing.assert_allclose(rot, env.tcp_rot, atol=1e-6)
        assert width == pytest.approx(env.width) and np.allclose(pos, env.tcp_pos)
        obs, done, info = env.step(env.current_action())  # holding still: it stays
        np.testing.assert_allclose(obs["robot0_eef_pos"], env.tcp_pos, atol=1e-3)
        assert not done and info["steps"] == 1 and not info["success"]
        assert env.step(env.current_action(), observe=False)[0] is None
        _, done, info = env.step(np.stack([env.current_action()] * 5))  # stops at the end
        assert done and info["reason"] == "time out" and info["steps"] == 3, info
        with pytest.raises(RuntimeError, match="has ended"):
            env.step(env.current_action())
    finally:
        env.close()


def test_demonstrations_record_the_mujoco_catalogue_and_a_config_that_reads_back(tmp_path):
    collect_demos("pull_drawer", tmp_path / "d.zarr", episodes=1, env_cfg=CFG, progress=False)
    with open_dataset(tmp_path / "d.zarr") as store:
        attrs, ids = store.attrs, store.episode(0, ["sim_object_id"])["sim_object_id"]
    assert attrs["object_kinds"] == list(OBJECT_KINDS)
    assert {attrs["object_kinds"][i] for i in ids} == {"knob"}
    assert TaskConfig.from_record(attrs["task_config"], "d.zarr") == CFG


def test_a_task_config_of_other_tasks_is_refused_naming_the_source_and_the_key():
    old = {"tactile_resolution": 32, "rgb_resolution": 64, "control_hz": 10.0, "substeps": 3,
           "max_steps": 0, "calibration": ""}  # fmt: skip
    with pytest.raises(ValueError, match=r"demos D\.zarr: .*'substeps'.*hand-written-physics"):
        TaskConfig.from_record(old, "demos D.zarr")
    with pytest.raises(ValueError, match=r"run R: unknown task config key\(s\) \['fov'\]"):
        TaskConfig.from_record({"fov": 60}, "run R")
    cfg = TaskConfig(max_steps=5)
    assert TaskConfig.from_record(asdict(cfg), "x") == cfg
