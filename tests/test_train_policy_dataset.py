"""Policy training on any dataset of the store's schema (``dataset=``): ours and a UMI-layout
``.zarr.zip``, the keys the inputs need, the resizing, and the per-stream latencies."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import tiny_policy_cfg
from scipy.spatial.transform import Rotation, Slerp

from exumi_jax import geometry
from exumi_jax.data.convert import export_umi
from exumi_jax.data.policy_dataset import Inputs, PolicyDataError
from exumi_jax.data.policy_samples import LatencyConfig, PolicyDataConfig, PolicySource
from exumi_jax.data.stats import ActionNormalizer
from exumi_jax.data.store import create_dataset, open_dataset
from exumi_jax.policy.config import PolicyTrainConfig
from exumi_jax.policy.trainer import run
from exumi_jax.pretraining.model import run_meta
from exumi_jax.sim.synthetic import SyntheticConfig, generate_dataset

ROOT = Path(__file__).resolve().parents[1]
FPS = 10.0
MEASURED = 0.1  # s: the latency process_session stores as attrs["latency_s"]
ZERO = LatencyConfig(0.0, 0.0, 0.0, 0.0, 0.0)
LOWDIM = ["robot0_eef_pos", "robot0_eef_rot_axis_angle", "robot0_gripper_width", "timestamp"]


@pytest.fixture(scope="module")
def ours(tmp_path_factory) -> Path:
    """4 synthetic episodes of our schema at 10 fps: 48 px camera, 16 px touch, and the
    session latency a processed recording carries."""
    path = tmp_path_factory.mktemp("ours") / "session.zarr"
    cfg = SyntheticConfig(episodes=4, seed=1, resolution=16, rgb_resolution=48,
                          episode_seconds=3.0, fps=FPS)  # fmt: skip
    generate_dataset(path, cfg, progress=False)
    with open_dataset(path, "a") as store:
        store.set_attrs(latency_s=MEASURED)
    return path


@pytest.fixture(scope="module")
def umi_zip(ours) -> Path:
    """``ours`` in UMI's layout (``import_zarr format=umi``), lossless so frames compare."""
    out = ours.parent / "umi.zarr.zip"
    export_umi(ours, out, lossless=True, progress=False)
    return out


def _cfg(dataset: Path, run_dir: Path, tactile: str, **data) -> PolicyTrainConfig:
    base = tiny_policy_cfg("unused", run_dir, tactile=tactile, steps=2)
    return PolicyTrainConfig(
        dataset=str(dataset), tactile=tactile, run_dir=str(run_dir),
        policy=replace(base.policy, image_size=32),
        policy_data=PolicyDataConfig(val_every=4, **data),
        trainer=replace(base.trainer, checkpoint_every=2), wandb="disabled",
    )  # fmt: skip


def _source(path: Path, **data) -> PolicySource:
    return PolicySource(path, PolicyDataConfig(val_every=4, **data), inputs=Inputs())


# ---------------------------------------------------------------------- the samples
def _pose10(rel: np.ndarray, width: np.ndarray) -> np.ndarray:
    rot6d = geometry.mat_to_rot6d(rel[:, :3, :3])
    return np.concatenate([rel[:, :3, 3], rot6d, width[:, None]], axis=1).astype(np.float32)


def _old_sample(ep: dict, t: int) -> dict[str, np.ndarray]:
    """The un-normalized sample of step ``t`` as it was made before latencies and observation
    down-sampling existed (a transcription, not a call of the module's code)."""
    poses, w, n = ep["poses"], ep["width"], len(ep["width"])
    steps = np.maximum(np.arange(t - 1, t + 1), 0)
    hist = np.maximum(steps[:, None] + np.arange(-3, 1)[None], 0)
    idx = np.minimum(np.arange(t + 1, t + 17), n - 1)
    return {
        "rgb": ep["rgb"][steps],
        "tactile": ep["tactile"][hist],
        "proprio": _pose10(geometry.relative_pose(poses[steps][-1], poses[steps]), w[steps]),
        "action": _pose10(geometry.relative_pose(poses[t], poses[idx]), w[idx] - w[t]),
    }


def test_unshifted_samples_are_bit_identical_to_the_old_ones_whatever_the_latency(ours):
    # the deployment latency (here the dataset's measured one) is recorded, not applied
    src = _source(ours)
    assert src.timing.down == 1 and src.cfg.shift == ZERO and src.latency != ZERO
    train = [(e, t) for e in src.splits["train"] for t in range(len(src.episodes[e]["width"]))]
    old = [_old_sample(src.episodes[e], t) for e, t in train]
    assert (
        src.action_stats.to_dict()
        == ActionNormalizer.fit(np.stack([o["action"] for o in old])).to_dict()
    )
    assert (
        src.proprio_stats.to_dict()
        == ActionNormalizer.fit(np.stack([o["proprio"] for o in old])).to_dict()
    )
    for split in ("train", "val"):
        for e, t in src.index[split]:
            o, new = _old_sample(src.episodes[e], int(t)), src.sample(e, t)
            want = {
                "obs_rgb": o["rgb"].astype(np.float32) / 255.0,
                "obs_tactile": o["tactile"].astype(np.float32) / 255.0,
                "obs_proprio": src.proprio_stats.normalize(o["proprio"]),
                "action": src.action_stats.normalize(o["action"]),
            }
            assert new.keys() == want.keys()
            for k, v in want.items():
                assert new[k].dtype == v.dtype and np.array_equal(new[k], v), (k, e, t)


def test_shifts_pick_the_frames_a_hand_computation_says(ours, tmp_path):
    """At 10 fps: camera 0.2 s = 2 frames, touch 0.1 s = 1, the pose 0.05 s = half a frame
    (interpolated), the width 0.1 s = 1, actions 0.3 s = 3 ahead; observations 2 frames
    apart. At t = 10 the observation steps are 8 and 10. The TCP turns steadily (0.05 rad a
    frame), so a wrong rotation between frames shows."""
    path = tmp_path / "turning.zarr"
    with open_dataset(ours) as a, create_dataset(path, {"fps": FPS}) as b:
        ep = a.episode(0, list(a.keys))
        axis = np.array([1.0, 2.0, 2.0]) / 3.0
        ep["robot0_eef_rot_axis_angle"] = (0.05 * np.arange(len(ep["timestamp"]))[:, None]
                                           * axis).astype(np.float32)  # fmt: skip
        b.append_episode(ep)
        b.append_episode(a.episode(1, list(a.keys)))
    lat = LatencyConfig(camera_s=0.2, tactile_s=0.1, robot_s=0.05, gripper_s=0.1, action_s=0.3)
    src = _source(path, shift=lat, obs_down_sample_steps=2)
    assert src.fps == FPS and src.timing.camera == pytest.approx(2.0)
    ep, t = src.episodes[0], 10
    assert len(ep["width"]) > 30
    s = src.sample(0, t)
    np.testing.assert_array_equal(s["obs_rgb"], ep["rgb"][[6, 8]] / np.float32(255.0))
    hist = [[4, 5, 6, 7], [6, 7, 8, 9]]  # the 4 frames up to 7 and up to 9
    np.testing.assert_array_equal(s["obs_tactile"], ep["tactile"][hist] / np.float32(255.0))

    def pose_at(x: float) -> np.ndarray:  # scipy's slerp, linear position
        i = int(np.floor(x))
        rot = Slerp([i, i + 1], Rotation.from_matrix(ep["poses"][i : i + 2, :3, :3]))([x])
        out = np.eye(4)
        out[:3, :3] = rot.as_matrix()[0]
        out[:3, 3] = (i + 1 - x) * ep["poses"][i, :3, 3] + (x - i) * ep["poses"][i + 1, :3, 3]
        return out

    now = pose_at(9.5)  # the current TCP pose as the policy sees it
    proprio = src.proprio_stats.unnormalize(s["obs_proprio"])
    want_prev = geometry.relative_pose(now, pose_at(7.5))
    np.testing.assert_allclose(proprio[0, :3], want_prev[:3, 3], atol=1e-6)
    np.testing.assert_allclose(proprio[0, 3:9], geometry.mat_to_rot6d(want_prev[:3, :3]),
                               atol=1e-5)  # fmt: skip
    np.testing.assert_allclose(proprio[:, 9], ep["width"][[7, 9]], atol=1e-6)
    act = src.action_stats.unnormalize(s["action"])
    first = geometry.relative_pose(now, ep["poses"][14])  # t + 3 + 1
    np.testing.assert_allclose(act[0, :3], first[:3, 3], atol=1e-6)
    np.testing.assert_allclose(act[0, 3:9], geometry.mat_to_rot6d(first[:3, :3]), atol=1e-5)
    np.testing.assert_allclose(act[:, 9], ep["width"][14:30] - ep["width"][9], atol=1e-6)


def test_the_measured_latency_is_the_default(ours, tmp_path):
    src = _source(ours, latency=LatencyConfig(action_s=0.2))
    board = MEASURED  # the board streams behind the camera (process_session's latency_s)
    assert src.latency == LatencyConfig(0.0, board, board, board, 0.2)
    plain = tmp_path / "plain.zarr"  # no latency stored: 0
    with open_dataset(ours) as a, create_dataset(plain, {"fps": FPS}) as b:
        b.append_episode(a.episode(0, list(a.keys)))
        b.append_episode(a.episode(1, list(a.keys)))
    assert _source(plain).latency == ZERO


# ---------------------------------------------------------------------- training
def test_trains_on_our_dataset_without_touch(ours, tmp_path):
    out = run(_cfg(ours, tmp_path / "none", "none"), progress=False)
    assert out["step"] == 2 and np.isfinite(out["eval"]["val/loss"])
    meta = run_meta(tmp_path / "none")
    assert set(meta["inputs"]) == {"camera0_rgb"}  # touch is neither read nor needed
    assert meta["config"]["task"] == "session"  # the dataset's name


def test_trains_on_our_dataset_with_touch_and_records_the_resize_and_latencies(ours, tmp_path):
    d = tmp_path / "direct"
    out = run(_cfg(ours, d, "direct", latency=LatencyConfig(camera_s=0.05)), progress=False)
    assert out["step"] == 2 and np.isfinite(out["eval"]["val/action_mse"])
    saved = json.loads((d / "config.json").read_text())
    b = MEASURED
    assert saved["policy_data"]["latency"] == {"camera_s": 0.05, "tactile_s": b, "robot_s": b,
                                               "gripper_s": b, "action_s": 0.0}  # fmt: skip
    assert saved["env"]["rgb_resolution"] == 32 and saved["env"]["control_hz"] == FPS
    meta = run_meta(d)
    assert meta["inputs"]["camera0_rgb"] == {"from": [48, 48], "to": [32, 32],
                                             "interpolation": "cv2.INTER_AREA"}  # fmt: skip
    assert meta["inputs"]["tactile_combined"]["to"] == [16, 16]
    assert meta["policy"]["image_size"] == 32 and meta["env"] == saved["env"]
    # the resize is cv2's INTER_AREA, frame by frame
    src = PolicySource(ours, PolicyDataConfig(val_every=4), inputs=Inputs(rgb_size=32))
    with open_dataset(ours) as store:
        frame = store.episode(0, ["camera0_rgb"])["camera0_rgb"][5]
    want = cv2.resize(frame, (32, 32), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(src.episodes[0]["rgb"][5], want)


def test_trains_on_the_umi_export_of_the_same_data(ours, umi_zip, tmp_path):
    out = run(_cfg(umi_zip, tmp_path / "umi", "direct"), progress=False)
    assert out["step"] == 2 and np.isfinite(out["eval"]["val/loss"])
    meta = run_meta(tmp_path / "umi")
    assert meta["inputs"]["tactile_combined"]["channels"].startswith("reversed")
    assert meta["config"]["task"] == "umi"
    # the reference channel order is read back as ours: the same frames as the source
    inputs = Inputs(rgb_size=32, channel_order=True)
    a, b = (PolicySource(p, PolicyDataConfig(val_every=4), inputs=inputs) for p in (ours, umi_zip))
    for key in ("rgb", "tactile", "poses", "width"):
        np.testing.assert_array_equal(a.episodes[2][key], b.episodes[2][key], err_msg=key)


# ---------------------------------------------------------------------- refusals
def test_a_dataset_lacking_a_key_the_inputs_read_exits_1_naming_it(ours, tmp_path):
    path = tmp_path / "no_touch.zarr"
    keys = ["camera0_rgb", *LOWDIM]
    with open_dataset(ours) as a, create_dataset(path, {"required_keys": keys, "fps": FPS}) as b:
        b.append_episode(a.episode(0, keys))
        b.append_episode(a.episode(1, keys))
    assert "obs_tactile" not in PolicySource(path, PolicyDataConfig(val_every=4),
                                             inputs=Inputs(tactile=False)).sample(0, 3)  # fmt: skip
    cmd = [sys.executable, "-m", "experiments.train_policy", f"dataset={path}",
           "tactile=direct", f"run_dir={tmp_path / 'run'}", "trainer.max_steps=2"]  # fmt: skip
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1, proc.stderr
    assert len(lines) == 1 and "'tactile_combined'" in lines[0] and str(path) in lines[0], lines
    assert not (tmp_path / "run" / "config.json").exists()


def test_a_shape_the_model_cannot_take_is_refused(ours, tmp_path):
    path = tmp_path / "bad.zarr"
    with open_dataset(ours) as a, create_dataset(path, {"fps": FPS}) as b:
        ep = a.episode(0, list(a.keys))
        ep["tactile_combined"] = np.ascontiguousarray(ep["tactile_combined"][:, :, :8])  # 16 x 8
        b.append_episode(ep)
    with pytest.raises(PolicyDataError, match="'tactile_combined' is 16 x 8 px"):
        PolicySource(path, PolicyDataConfig(val_every=4), inputs=Inputs(rgb_size=32))
    with pytest.raises(ValueError, match="apply to dataset= runs"):
        PolicyTrainConfig(task="peg_in_hole", policy_data=PolicyDataConfig(obs_down_sample_steps=2))
    with pytest.raises(ValueError, match="latency.robot_s must be in"):
        LatencyConfig(robot_s=-0.1)
