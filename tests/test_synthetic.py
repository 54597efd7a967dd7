"""The synthetic play-data generator: physics-driven contact, labels, modes, determinism."""

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from exumi_jax.data.store import open_dataset
from exumi_jax.data.tactile import active_share
from exumi_jax.sim.play import PlaySimulator
from exumi_jax.sim.scene import OBJECT_KINDS, sample_object
from exumi_jax.sim.synthetic import EpisodeRenderer, SyntheticConfig, generate_dataset

ROOT = Path(__file__).resolve().parents[1]


def _tree_digest(path: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(path)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def test_episode_schema_and_labels(tiny_dataset, tiny_cfg):
    ds = open_dataset(tiny_dataset)
    assert ds.num_episodes == tiny_cfg.episodes
    ep = ds.episode(1)
    n = len(ep["timestamp"])
    r = tiny_cfg.resolution
    assert ep["tactile_combined"].shape == (n, r, r, 3) and ep["tactile_combined"].dtype == np.uint8
    assert ep["camera0_rgb"].shape == (n, r, r, 3)
    assert ep["robot0_eef_pos"].shape == (n, 3) and ep["robot0_eef_pos"].dtype == np.float32
    assert ep["robot0_eef_rot_axis_angle"].shape == (n, 3)
    assert ep["robot0_gripper_width"].shape == (n, 1)
    np.testing.assert_allclose(
        np.diff(ep["timestamp"]), 1 / tiny_cfg.fps, atol=1e-6
    )  # float64 at 1.7e9 s
    assert ep["sim_normal_force"].shape == (n, 2)
    assert ep["sim_tangential_force"].shape == (n, 2, 2)
    assert ep["sim_contact_center"].shape == (n, 2, 2)
    assert ep["sim_slip"].dtype == bool and ep["sim_object_id"].dtype == np.int32
    # contact centre is in [0, 1] exactly when there is a normal force, -1 otherwise
    touching = ep["sim_normal_force"] > 0
    cc = ep["sim_contact_center"]
    assert np.all((cc[touching] >= 0) & (cc[touching] <= 1))
    assert np.all(cc[~touching] == -1)
    # widths in metres, within the gripper's travel
    assert 0 < ep["robot0_gripper_width"].min() and ep["robot0_gripper_width"].max() <= 0.1 + 1e-6
    attrs = ds.attrs
    assert attrs["source"] == "synthetic" and attrs["fps"] == tiny_cfg.fps
    assert attrs["tactile"]["calibration_left"]["mm_per_pixel"] > 0


def test_same_seed_byte_identical_other_seed_differs(tmp_path):
    cfg = SyntheticConfig(episodes=2, seed=11, resolution=16, episode_seconds=1.5)
    a, b, c = tmp_path / "a.zarr", tmp_path / "b.zarr", tmp_path / "c.zarr"
    generate_dataset(a, cfg, progress=False)
    generate_dataset(b, cfg, progress=False)
    generate_dataset(
        c, SyntheticConfig(episodes=2, seed=12, resolution=16, episode_seconds=1.5), progress=False
    )
    assert _tree_digest(a) == _tree_digest(b)
    assert _tree_digest(a) != _tree_digest(c)


def test_play_is_contact_rich_and_task_is_sparse():
    def share(mode):
        cfg = SyntheticConfig(mode=mode, resolution=24, episode_seconds=6.0, seed=5)
        r = EpisodeRenderer(cfg)
        act = [r.episode(i)["sim_active"] for i in range(10)]
        return np.concatenate(act).mean()

    assert share("play") > 0.6
    assert share("task") < 0.1


def test_active_label_agrees_with_the_stored_tactile_image(tiny_dataset, tiny_cfg):
    """The 3-channel image encodes |g - r| * scale, so activity can be re-derived from it."""
    ep = open_dataset(tiny_dataset).episode(0)
    rep = ep["tactile_combined"].astype(np.int32)
    diff_img = np.maximum(rep[..., 1], rep[..., 2])
    contact = ep["sim_normal_force"].max(axis=1) > 0
    strong = diff_img.reshape(len(rep), -1).max(axis=1)
    # frames without any contact show no large difference; active frames do
    assert np.all(strong[~contact] < tiny_cfg.tactile_scale * tiny_cfg.pixel_threshold)
    assert np.all(
        strong[ep["sim_active"]] > tiny_cfg.tactile_scale * tiny_cfg.pixel_threshold * 0.5
    )


def test_contact_follows_actions_closing_starts_opening_ends():
    """Contact begins only after the width drops below the object, ends after it opens."""
    for seed in range(3):
        rng = np.random.default_rng(seed)
        obj = sample_object(rng, "sphere")
        frames = list(PlaySimulator(obj, rng, duration=3.0).run())
        both = np.array(
            [fs.contacts[0] is not None and fs.contacts[1] is not None for fs in frames]
        )
        width = np.array([fs.width for fs in frames])
        # the play really grasps: a run of two-pad contact, and free frames around it
        assert both.sum() >= 10 and (~both).sum() >= 10, (seed, both.sum())
        # both pads touching means the fingers are closer than the object is wide
        assert np.all(width[both] < 2 * obj.half_width)
        assert not np.any(both[width > 2 * obj.half_width + 1e-4])
        # contact starts as the gripper closes (grasp) and ends as it opens (release)
        starts = np.flatnonzero(both[1:] & ~both[:-1]) + 1
        ends = np.flatnonzero(~both[1:] & both[:-1]) + 1
        assert len(starts) >= 1 and len(ends) >= 1
        assert np.all(width[starts] < width[starts - 1])
        assert np.all(width[ends] > width[ends - 1])
        assert {frames[i].primitive for i in starts} == {"grasp"}
        assert {frames[i].primitive for i in ends} == {"release"}


def test_left_and_right_see_mirrored_contacts():
    rng = np.random.default_rng(2)
    obj = sample_object(rng, "cylinder")
    sim = PlaySimulator(obj, rng, duration=3.0)
    seen = 0
    for fs in sim.run():
        left, right = fs.contacts
        if left is not None and right is not None:
            seen += 1
            assert left.center_mm[0] == pytest.approx(-right.center_mm[0])
            assert left.center_mm[1] == pytest.approx(right.center_mm[1])
            assert np.cos(left.angle_rad) == pytest.approx(-np.cos(right.angle_rad))
            assert left.penetration_mm == pytest.approx(right.penetration_mm)
    assert seen > 10


def test_every_object_kind_gets_touched():
    cfg = SyntheticConfig(resolution=16, episode_seconds=3.0, seed=1)
    for kind in OBJECT_KINDS:
        cfg.objects = [kind]
        ep = EpisodeRenderer(cfg).episode(0)
        assert ep["sim_active"].mean() > 0.2, kind
        assert np.all(ep["sim_object_id"] == OBJECT_KINDS.index(kind))


def _run_primitives(kind, seed, names):
    """Step a simulator through named primitives, feeding the gel model's state back."""
    cfg = SyntheticConfig(resolution=24, seed=seed)
    r = EpisodeRenderer(cfg)
    rng = np.random.default_rng(seed)
    sim = PlaySimulator(sample_object(rng, kind), rng)
    noise = np.random.default_rng(0)
    rows = []
    for name in names:
        for fs in getattr(sim, name)():
            states = [
                m.render(c, noise)[1]
                for m, c in ((r.left, fs.contacts[0]), (r.right, fs.contacts[1]))
            ]
            sim.feedback(*states)
            rows.append((fs.primitive, states))
    return rows, r.left.gel.friction


def test_lifting_loads_the_pads_with_gravity_within_friction():
    rows, mu = _run_primitives("cylinder", 1, ["approach", "grasp", "lift"])
    lifted = [st for name, st in rows if name == "hold"][-5:]  # holding it up in the air
    for left, right in lifted:
        assert left.normal_n > 0 and right.normal_n > 0
        # gravity pulls the object down: a tangential load on both pads, inside the friction cone
        ft = np.hypot(*left.tangential_n)
        assert 0.05 < ft <= mu * left.normal_n + 1e-9
    before = [st for name, st in rows if name == "approach"]
    assert all(s.normal_n == 0 for pair in before for s in pair)


def test_sliding_the_pads_over_the_object_slips():
    rows, mu = _run_primitives("cylinder", 2, ["slide"])
    sliding = [st for name, st in rows if name == "slide" and st[0].normal_n > 0]
    assert len(sliding) > 5
    slips = [left.slip for left, _ in sliding]
    assert np.mean(slips) > 0.5
    for left, _ in sliding:
        if left.slip:  # kinetic friction: the tangential force sits on the Coulomb limit
            assert np.hypot(*left.tangential_n) == pytest.approx(mu * left.normal_n, rel=1e-6)


def test_reference_frames_of_both_pads_are_inactive(tiny_cfg):
    r = EpisodeRenderer(tiny_cfg)
    for model in (r.left, r.right):
        img, _ = model.render(None, np.random.default_rng(0))
        assert active_share(img, model.reference(), tiny_cfg.pixel_threshold) == 0


def test_config_validation():
    with pytest.raises(ValueError, match="mode must be"):
        SyntheticConfig(mode="party")
    with pytest.raises(ValueError, match="objects must be"):
        SyntheticConfig(objects=["sphere", "teapot"])
    with pytest.raises(ValueError, match="episodes must be"):
        SyntheticConfig(episodes=0)


def _run(args, tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, "-m", "experiments.make_synthetic", *args],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_cli_writes_a_dataset_and_rejects_bad_keys(tmp_path):
    out = tmp_path / "cli.zarr"
    res = _run(
        [
            f"out={out}",
            "episodes=2",
            "seed=3",
            "mode=task",
            "resolution=16",
            "episode_seconds=1.5",
            "progress=false",
        ],
        tmp_path,
    )
    assert res.returncode == 0, res.stderr
    assert "active frames" in res.stdout
    ds = open_dataset(out)
    assert ds.num_episodes == 2 and ds.attrs["generator_config"]["mode"] == "task"
    assert not any(p.name.endswith(".log") for p in tmp_path.iterdir())
    bad = _run([f"out={tmp_path / 'x.zarr'}", "episodez=2"], tmp_path)
    assert bad.returncode != 0 and "episodez" in bad.stderr
    again = _run([f"out={out}", "episodes=1"], tmp_path)
    assert again.returncode == 2 and "exists" in again.stderr
    worse = _run([f"out={tmp_path / 'y.zarr'}", "mode=party"], tmp_path)
    assert worse.returncode == 2 and "mode must be" in worse.stderr
