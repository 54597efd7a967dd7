"""Policy data, training through the shared loop, resume, and closed-loop evaluation."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys

import jax
import numpy as np
import pytest
from conftest import POLICY_ENV as ENV
from conftest import tiny_policy_cfg

from exumi_jax import geometry
from exumi_jax.data.policy_samples import (
    PolicyDataConfig,
    PolicySource,
    observation,
    pose_mats,
    relative_actions,
)
from exumi_jax.policy.runner import PolicyController, chunk_to_actions
from exumi_jax.policy.trainer import load_policy, run
from exumi_jax.sim.tasks import make_expert, make_task
from exumi_jax.sim.tasks.demos import collect_demos
from exumi_jax.sim.tasks.rollout import rollout


@pytest.fixture(scope="module")
def demos(peg_demos):
    return peg_demos


_cfg = tiny_policy_cfg


def test_demos_keep_successes_and_record_every_seed(demos):
    src = PolicySource(demos, PolicyDataConfig(val_every=4))
    assert len(src.episodes) == 12
    assert len(src.splits["val"]) == 3 and src.has_split("val")
    from exumi_jax.data.store import open_dataset

    attrs = open_dataset(demos).attrs
    assert attrs["task"] == "peg_in_hole" and attrs["fps"] == 10.0
    assert attrs["summary"]["seeds_tried"] == len(attrs["demos"]) >= 12
    with pytest.raises(FileExistsError, match="overwrite"):
        collect_demos("peg_in_hole", demos, episodes=1, env_cfg=ENV, progress=False)


def test_samples_follow_the_umi_convention(demos):
    src = PolicySource(demos, PolicyDataConfig(val_every=4))
    ep = src.episodes[0]
    n = len(ep["width"])
    act = relative_actions(ep["poses"], ep["width"], 2, 16)
    # the first action is the next pose seen from the current one; the chunk holds the last
    # pose after the episode's end
    want = geometry.relative_pose(ep["poses"][2], ep["poses"][3])
    np.testing.assert_allclose(act[0, :3], want[:3, 3], atol=1e-6)
    np.testing.assert_allclose(act[-1], relative_actions(ep["poses"], ep["width"], 2, n)[-1])
    # relative -> absolute gives back the recorded poses (what the controller executes)
    absolute = chunk_to_actions(act.astype(np.float64), ep["poses"][2], ep["width"][2])
    idx = np.minimum(np.arange(3, 19), n - 1)
    np.testing.assert_allclose(absolute[:, :3], ep["poses"][idx, :3, 3], atol=1e-5)
    np.testing.assert_allclose(absolute[:, 9], ep["width"][idx], atol=1e-6)
    s = src.sample(0, 0)  # before the start: the first frame repeated
    np.testing.assert_array_equal(s["obs_rgb"][0], s["obs_rgb"][1])
    assert s["obs_tactile"].shape == (2, 4, 16, 16, 3) and s["action"].shape == (16, 10)
    val = list(src.loader("val", 8))
    assert sum(int(b["valid"].sum()) for b in val) == src.info("val")["samples_per_epoch"]


@pytest.fixture(scope="module")
def drawer_demos(tmp_path_factory):
    """4 pull_drawer demonstrations: the heavy drawers' squeeze is 2 steps of ~35 (peg_in_hole
    never changes the width)."""
    path = tmp_path_factory.mktemp("drawer") / "drawer.zarr"
    collect_demos("pull_drawer", path, episodes=4, env_cfg=ENV, progress=False)
    return path


def test_width_change_weight_draws_the_squeezes_more_often(drawer_demos):
    """Weight 1 is the uniform draw of earlier versions; weight w draws the steps whose chunk
    changes the width w times as often as the others, as the share of such steps shows."""
    demos = drawer_demos
    uniform = PolicySource(demos, PolicyDataConfig(val_every=4))
    changes = uniform.width_changes
    n, m = len(changes), int(changes.sum())
    assert 0 < m < n and uniform.info()["width_change_samples"] == m
    want_idx = [int(np.random.default_rng([0, i]).integers(n)) for i in range(16)]
    batch = next(iter(uniform.loader("train", 16)))
    for i, k in enumerate(want_idx):  # the same stream as before the option existed
        np.testing.assert_array_equal(
            batch["action"][i], uniform.sample(*uniform.index["train"][k])["action"]
        )
    w = 6.0
    heavy = PolicySource(demos, PolicyDataConfig(val_every=4, width_change_weight=w))
    draws = 1024
    batches = heavy.loader("train", 64)
    moved = 0
    for b in itertools.islice(batches, draws // 64):
        # a drawn step changes the width iff its (normalized) width actions do
        width = heavy.action_stats.unnormalize(b["action"])[..., -1]
        moved += int((np.abs(width).max(axis=1) > heavy.cfg.width_change_m).sum())
    share = w * m / (w * m + n - m)
    assert abs(moved / draws - share) < 4 * np.sqrt(share * (1 - share) / draws), (moved, share)
    with pytest.raises(ValueError, match="width_change_weight must be >= 1"):
        PolicyDataConfig(width_change_weight=0.5)


def test_live_observation_matches_the_training_sample(demos):
    """The controller builds its observation from the live frames exactly as the dataset does."""
    env = make_task("peg_in_hole", ENV)
    _, frames = rollout(env, make_expert(env), 0, record=True)
    src = PolicySource(demos, PolicyDataConfig(val_every=4))
    e = 0  # demonstration 0 is seed 0
    t = 5
    h = frames[: t + 1]
    poses = pose_mats(np.stack([f["robot0_eef_pos"] for f in h]),
                      np.stack([f["robot0_eef_rot_axis_angle"] for f in h]))  # fmt: skip
    live = observation(
        np.stack([f["camera0_rgb"] for f in h]), np.stack([f["tactile_combined"] for f in h]),
        poses, np.array([f["robot0_gripper_width"][0] for f in h]), t, src.proprio_stats,
    )  # fmt: skip
    stored = src.sample(e, t)
    for k, v in live.items():
        np.testing.assert_allclose(v, stored[k], atol=1e-5, err_msg=k)


def test_policy_trains_resumes_exactly_and_runs_closed_loop(demos, tmp_path):
    straight = run(_cfg(demos, tmp_path / "a"), progress=False, return_state=True)
    run(_cfg(demos, tmp_path / "b"), progress=False, stop_at=3)
    resumed = run(_cfg(demos, tmp_path / "b"), progress=False, return_state=True)
    for a, b in zip(jax.tree.leaves(straight["state"]), jax.tree.leaves(resumed["state"]),
                    strict=True):  # fmt: skip
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    ev = straight["eval"]
    assert {"val/loss", "val/action_mse", "val/action_mse_mean_chunk"} <= set(ev)
    rows = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert rows[0]["train/loss"] > 0

    policy = load_policy(tmp_path / "a")
    assert policy.task == "peg_in_hole" and policy.env.rgb_resolution == 32
    env = make_task("peg_in_hole", policy.env)
    ctrl = PolicyController(policy)
    outcome, frames = rollout(env, ctrl, 1_000_000, record=True)
    assert ctrl.plans == -(-outcome.steps // 8)  # one plan per 8 executed actions
    assert len(frames) == outcome.steps + 1

    # the entry point's path for a run dir (in process: the subprocess path is tested below)
    from experiments.eval_policy import EvalPolicyConfig
    from experiments.eval_policy import run as eval_policy

    out = tmp_path / "eval"
    eval_policy(EvalPolicyConfig(task="peg_in_hole", policy=str(tmp_path / "a"), episodes=2,
                                 gifs=1, out=str(out), progress=False))  # fmt: skip
    result = json.loads((out / "eval.json").read_text())
    assert result["episodes"] == 2 and 0.0 <= result["success_rate"] <= 1.0
    assert len(result["outcomes"]) == 2 and len(list((out / "rollouts").glob("*.gif"))) == 1


def test_eval_policy_cli_scripted(tmp_path):
    out = tmp_path / "e"
    cmd = [sys.executable, "-m", "experiments.eval_policy", "task=put_ball", "policy=expert",
           "episodes=3", "gifs=0", f"out={out}", "progress=false", "env.rgb_resolution=32"]  # fmt: skip
    proc = subprocess.run(cmd, check=True, capture_output=True, text=True)
    result = json.loads((out / "eval.json").read_text())
    assert result["success_rate"] == 1.0 and result["episodes"] == 3
    assert "success 3/3" in proc.stdout
    bad = subprocess.run(cmd[:4] + ["policy=nowhere"], capture_output=True, text=True)
    assert bad.returncode != 0 and "nowhere" in bad.stderr
