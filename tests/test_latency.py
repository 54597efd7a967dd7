import json
import os
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from exumi_jax.data.raw.latency import (
    LatencyError,
    _marker_x,
    calibrate_latency,
    estimate_latency,
    load_fisheye_intrinsics,
)
from exumi_jax.data.raw.video_meta import mp4_creation_time
from exumi_jax.sim.synthetic_sweep import ArucoSweepConfig, render_sweep

SMALL = dict(seconds=8.0, width=320, height=180, px_per_m=900.0)


@pytest.fixture(scope="module")
def sweep30(tmp_path_factory):
    path = tmp_path_factory.mktemp("sweep") / "sweep30.mp4"
    return path, render_sweep(path, ArucoSweepConfig(**SMALL))


@pytest.mark.parametrize("fps", [30.0, 60.0])
def test_recovers_the_latency_under_a_millisecond(tmp_path, fps):
    cfg = ArucoSweepConfig(
        **SMALL, fps=fps, latency=-0.0417 if fps == 60 else 0.1234, seed=int(fps)
    )
    truth = render_sweep(tmp_path / "s.mp4", cfg)
    res = calibrate_latency(
        tmp_path / "s.mp4", truth.pose_time, truth.pose, tmp_path / "lat.json", progress=False
    )
    assert abs(res["latency_s"] - truth.latency) < 1e-3
    assert res["verdict"] == "good" and res["sign"] == -1  # marker moves against the gripper
    assert res["detections"] < res["frames"]  # occluded frames really were dropped
    doc = json.loads((tmp_path / "lat.json").read_text())
    assert doc["latency_s"] == res["latency_s"] and (tmp_path / "lat.png").stat().st_size > 10_000


def test_fit_is_scale_and_sign_free_and_widens_beyond_the_initial_range(sweep30):
    _, truth = sweep30
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(truth.pose_time[0] + 6, truth.pose_time[-1] - 1, 300))
    x_ar = np.interp(t, truth.pose_time, truth.pose[:, 0])
    # a "camera" that sees the same motion 4.2 s earlier, scaled and flipped, in pixels
    cam_t = t - 4.2
    for scale in (-350.0, 0.01):
        fit = estimate_latency(cam_t, scale * x_ar + 7.0, truth.pose_time, truth.pose[:, 0])
        assert abs(fit.latency_s - 4.2) < 1e-3
        assert fit.sign == np.sign(scale) and fit.search_range[1] > 3.0


def test_no_marker_small_motion_and_no_overlap_fail_with_reasons(tmp_path, sweep30):
    path, truth = sweep30
    blank = render_sweep(tmp_path / "blank.mp4", ArucoSweepConfig(**SMALL, occluded_share=1.0))
    with pytest.raises(LatencyError, match="no marker seen"):
        calibrate_latency(tmp_path / "blank.mp4", blank.pose_time, blank.pose, progress=False)
    still = render_sweep(tmp_path / "still.mp4", ArucoSweepConfig(**{**SMALL, "px_per_m": 1.0}))
    with pytest.raises(LatencyError, match="motion too small"):
        calibrate_latency(tmp_path / "still.mp4", still.pose_time, still.pose, progress=False)
    with pytest.raises(LatencyError, match="no overlap in time"):
        calibrate_latency(path, truth.pose_time + 3600, truth.pose, progress=False)
    with pytest.raises(LatencyError, match="no creation time"):
        w = cv2.VideoWriter(str(tmp_path / "n.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30, (64, 48))
        w.write(np.zeros((48, 64, 3), np.uint8))
        w.release()
        calibrate_latency(tmp_path / "n.mp4", truth.pose_time, truth.pose, progress=False)


def test_poor_fit_is_an_error_and_still_written(tmp_path, sweep30):
    path, truth = sweep30
    rng = np.random.default_rng(1)
    scrambled = truth.pose.copy()
    scrambled[:, 0] = rng.permutation(scrambled[:, 0])
    with pytest.raises(LatencyError, match="best fit is poor"):
        calibrate_latency(path, truth.pose_time, scrambled, tmp_path / "l.json", progress=False)
    assert json.loads((tmp_path / "l.json").read_text())["verdict"] == "failed"


def test_video_start_does_not_depend_on_the_time_zone(sweep30):
    path, truth = sweep30
    got = []
    old = os.environ.get("TZ")
    try:
        for tz in ("UTC", "Asia/Shanghai", "America/Los_Angeles"):
            os.environ["TZ"] = tz
            time.tzset()
            got.append(mp4_creation_time(path))
    finally:
        os.environ.pop("TZ") if old is None else os.environ.__setitem__("TZ", old)
        time.tzset()
    assert got == [float(ArucoSweepConfig().start)] * 3


def test_fisheye_intrinsics_give_metric_marker_position(tmp_path):
    doc = {
        "intrinsic_type": "FISHEYE",
        "image_width": 2704,
        "image_height": 2028,
        "intrinsics": {
            "focal_length": 796.9, "principal_pt_x": 1354.4, "principal_pt_y": 1011.0,
            "radial_distortion_1": -0.0139, "radial_distortion_2": -0.0273,
            "radial_distortion_3": 0.0203, "radial_distortion_4": -0.0064,
        },
    }  # fmt: skip
    (tmp_path / "gopro.json").write_text(json.dumps(doc))
    k, d = load_fisheye_intrinsics(tmp_path / "gopro.json", frame_size=(1352, 1014))
    assert k[0, 0] == pytest.approx(796.9 / 2) and k[1, 2] == pytest.approx(1011.0 / 2)
    half = 0.03
    obj = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
    for x in (-0.12, 0.0, 0.07):
        rvec, tvec = np.array([0.1, -0.2, 0.05]), np.array([x, 0.02, 0.4])
        img, _ = cv2.fisheye.projectPoints(obj.reshape(1, 4, 3), rvec, tvec, k, d)
        assert _marker_x(img.reshape(4, 2), 0.06, (k, d)) == pytest.approx(x, abs=1e-4)


def test_cli_writes_json_and_fails_in_one_line(tmp_path, sweep30):
    path, truth = sweep30
    np.savez(tmp_path / "POSES.npz", time=truth.pose_time, pose=truth.pose)
    cmd = [sys.executable, "-m", "experiments.calibrate_latency", f"video={path}"]
    cmd += [f"poses={tmp_path / 'POSES.npz'}", f"out={tmp_path / 'latency.json'}", "progress=false"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    got = json.loads((tmp_path / "latency.json").read_text())["latency_s"]
    assert abs(got - truth.latency) < 1e-3
    r = subprocess.run(
        cmd[:3] + [f"video={tmp_path / 'missing.mp4'}"] + cmd[4:], capture_output=True, text=True
    )
    assert r.returncode == 1 and "missing.mp4" in r.stderr.strip().splitlines()[-1]
