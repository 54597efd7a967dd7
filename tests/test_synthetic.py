"""The synthetic play-data generator on MuJoCo: contact from the physics, slip, labels, modes,
determinism."""

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from exumi_jax.data.store import open_dataset
from exumi_jax.data.tactile import active_share
from exumi_jax.sim.physics.contacts import pad_contacts
from exumi_jax.sim.physics.objects import OBJECT_KINDS
from exumi_jax.sim.physics.play import OBJECT_NAME, PLAY_KINDS, PlayScript, sample_play_object
from exumi_jax.sim.physics.scene import PAD_FRICTION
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
    generate_dataset(b, cfg, progress=False, workers=2)  # two processes: the same bytes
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


def _frames(kind, seed, duration=4.0, script=None):
    """``(PlayFrame, left PadContact, right PadContact)`` per frame of a MuJoCo play episode of
    ``kind`` (or of ``script(play)``'s primitives), with the object's spec."""
    r = EpisodeRenderer(SyntheticConfig(resolution=16, seed=seed))
    rng = np.random.default_rng(seed)
    obj = sample_play_object(rng, kind)
    play = PlayScript(r.world, obj, rng, duration=duration)
    if script is not None:
        play.start()
    frames = play.run() if script is None else script(play)
    rows = [(f, *pad_contacts(r.world, (r.left, r.right))) for f in frames]
    return rows, obj, r.world


def _touching(pad) -> bool:
    return pad.points > 0 and pad.state.normal_n > 0.05


def test_contact_follows_actions_closing_starts_opening_ends():
    """Two-pad contact (MuJoCo's, not a script's) begins only while the fingers close on the
    object and ends only while they open."""
    for kind, seed in (("sphere", 0), ("cylinder", 1), ("box", 2)):
        rows, obj, _ = _frames(kind, seed)
        both = np.array([_touching(left) and _touching(right) for _, left, right in rows])
        width = np.array([f.width for f, _, _ in rows])
        names = [f.primitive for f, _, _ in rows]
        assert both.sum() >= 10 and (~both).sum() >= 10, (kind, both.sum())
        starts = np.flatnonzero(both[1:] & ~both[:-1]) + 1
        ends = np.flatnonzero(~both[1:] & both[:-1]) + 1
        assert len(starts) >= 1 and len(ends) >= 1, kind
        assert {names[i] for i in starts} <= {"grasp", "squeeze"}, kind
        assert {names[i] for i in ends} <= {"release"}, kind
        assert np.all(width[starts] <= width[starts - 1]), kind
        assert np.all(width[ends] >= width[ends - 1]), kind
        # nothing touches before the first grasp, while the fingers are open wider than it
        assert not both[: starts[0]].any()


def test_every_object_kind_gets_touched_and_labelled():
    cfg = SyntheticConfig(resolution=16, episode_seconds=3.0, seed=1)
    for kind in PLAY_KINDS:
        cfg.objects = [kind]
        ep = EpisodeRenderer(cfg).episode(0)
        assert ep["sim_active"].mean() > 0.2, kind
        assert np.all(ep["sim_object_id"] == OBJECT_KINDS.index(kind))


def _lift_and_hold(play):
    yield from play.approach()
    yield from play.grasp("firm")
    up = play.pos + np.array([0.0, 0.0, 0.05])
    yield from play._go(0.8, "lift", pos=up)
    yield from play._go(0.6, "hold")


def test_lifting_loads_the_pads_with_the_weight_inside_the_friction_cone():
    rows, obj, world = _frames("box", 3, script=_lift_and_hold)
    held = [(left, right) for f, left, right in rows if f.primitive == "hold"][-8:]
    assert world.data.body(OBJECT_NAME).xpos[2] > obj.rest_height() + 0.04  # it came up
    for left, right in held:
        # the pads carry the weight (MuJoCo's contact forces) along their u, the TCP's approach
        # (down) on the left pad and up on the mirrored right one, each inside its friction cone
        weight = left.state.tangential_n[0] - right.state.tangential_n[0]
        assert weight == pytest.approx(obj.mass * 9.81, rel=0.1)
        for p in (left, right):
            assert np.hypot(*p.state.tangential_n) <= PAD_FRICTION * p.state.normal_n * 1.01
            assert not p.state.slip
    approach = [(left, right) for f, left, right in rows if f.primitive == "approach"]
    assert not any(_touching(p) for pair in approach for p in pair)


def _pinch_and_slide(play):
    yield from play.approach()
    yield from play.grasp("light")
    rot = play.world.tcp_pose()[1]
    yield from play._go(0.6, "slide", pos=play.pos - 0.008 * rot[:, 2])  # up along the knob


def test_sliding_the_pads_along_a_fixed_knob_slips_and_holding_it_does_not():
    rows, obj, _ = _frames("knob", 4, script=_pinch_and_slide)
    pads = [(f.primitive, left, right) for f, left, right in rows]
    hold = [a.state.slip or b.state.slip for name, a, b in pads if name == "hold"]
    slide = [a.state.slip or b.state.slip for name, a, b in pads[-12:] if name == "slide"]
    assert len(hold) >= 3 and not any(hold[-3:])
    assert len(slide) >= 8 and np.mean(slide) > 0.7


def test_play_data_slips_in_a_tenth_of_its_frames_and_in_most_episodes():
    cfg = SyntheticConfig(resolution=16, episode_seconds=4.0, seed=0)
    r = EpisodeRenderer(cfg)
    slip = [r.episode(i)["sim_slip"] for i in range(6)]
    assert np.concatenate(slip).mean() >= 0.1
    assert sum(s.any() for s in slip) >= 5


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
    with pytest.raises(ValueError, match="camera must be"):
        SyntheticConfig(camera="pinhole")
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
