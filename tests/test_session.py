"""End to end: a synthetic raw session with known truth -> latency -> dataset -> report."""

import hashlib
import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from exumi_jax.data.raw.session import ProcessConfig, SessionError, process_session
from exumi_jax.data.store import open_dataset
from exumi_jax.sim.synthetic_session import SessionConfig, SessionTruth, make_session


def rotation_error_deg(rv_a, rv_b):
    """Angle (deg) between rotation vectors, row by row."""
    return np.rad2deg((Rotation.from_rotvec(rv_a).inv() * Rotation.from_rotvec(rv_b)).magnitude())


CFG = ProcessConfig(resolution=64, rgb_resolution=48, progress=False)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("raw") / "session"
    truth = make_session(
        root, SessionConfig(tracking_gap_demo=1, short_demo=True, late_demo=True, tactile_fps=20)
    )
    return root, truth


@pytest.fixture(scope="module")
def processed(session, tmp_path_factory):
    root, truth = session
    work = tmp_path_factory.mktemp("work")
    shutil.copytree(root, work / "session")
    before = _hashes(work / "session")
    out = work / "ds.zarr"
    report = process_session(work / "session", out, CFG)
    return work / "session", out, report, before, truth


def _hashes(root):
    return {
        str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and "processed" not in p.parts
    }


def test_recovers_latency_poses_widths_and_tactile(processed):
    root, out, report, _, truth = processed
    assert abs(report["latency_s"] - truth.latency) < 1e-3
    lat = json.loads((root / "processed" / "latency.json").read_text())
    assert lat["latency_s"] == report["latency_s"] and (root / "processed" / "latency.png").exists()
    ds = open_dataset(out)
    assert ds.num_episodes == 2
    assert ds.attrs["fps"] == pytest.approx(30.0, abs=0.01)  # from the frame times
    for i in range(2):
        ep = ds.episode(i)
        t = ep["timestamp"]
        assert np.all(np.diff(t) > 0) and t[0] == pytest.approx(truth.demo_starts[2 * i], abs=1e-6)
        pos, rv = SessionTruth.tcp(t)
        assert np.abs(ep["robot0_eef_pos"] - pos).max() < 3e-3  # m, with 0.5 mm AR noise
        assert rotation_error_deg(ep["robot0_eef_rot_axis_angle"], rv).max() < 0.5
        width = ep["robot0_gripper_width"][:, 0]
        assert np.abs(width - SessionTruth.width(t)).max() < 1e-3  # through the 4095->0 wrap
        assert width.min() < 0.03  # the closed end of the travel (past the wrap) is included
        assert ep["tactile_combined"].shape == (len(t), 64, 64, 3)
        assert ep["camera0_rgb"].shape == (len(t), 48, 48, 3)
        red_left = ep["camera0_rgb"][:, 24, 4]
        assert red_left[:, 0].mean() > 180 > red_left[:, 2].mean()  # stored as RGB
        # the darker channel lights up exactly when the pads press (4 cm and below)
        press = (ep["tactile_combined"][..., 2] > 40).mean(axis=(1, 2))
        contact = SessionTruth.contact(t)
        assert np.corrcoef(press, contact)[0, 1] > 0.9
        assert press[contact == 0].max() < 0.01


def test_report_keeps_and_drops_with_reasons(processed):
    root, _, report, _, _ = processed
    by = {d["video"]: d for d in report["demos"]}
    assert [v for v, d in by.items() if d["kept"]] == ["demo_000.mp4", "demo_002.mp4"]
    assert "tracking gap" in by["demo_001.mp4"]["reason"]
    assert "shorter than 30 frames" in by["demo_short.mp4"]["reason"]
    assert "outside the pose stream" in by["demo_late.mp4"]["reason"]
    assert report["usable_share"] == pytest.approx(2 / 5)
    assert report["usable_frames"] == 180 and report["total_frames"] == 370
    on_disk = json.loads((root / "processed" / "report.json").read_text())
    assert on_disk["usable_demos"] == 2


def test_rerun_is_idempotent_and_raw_files_are_untouched(processed):
    root, out, _, before, _ = processed
    again = process_session(root, out, CFG)
    assert open_dataset(out).num_episodes == 2
    assert [d["reason"] for d in again["demos"] if d["kept"]] == ["already in the dataset"] * 2
    assert _hashes(root) == before


def test_missing_stream_and_backwards_times_are_reported(session, tmp_path):
    root, _ = session
    s = tmp_path / "s"
    shutil.copytree(root, s)
    shutil.rmtree(s / "streams" / "tactile_left")
    with np.load(s / "streams" / "gripper" / "chunk_000001.npz") as z:
        g = dict(z)
    g["time"][5] = g["time"][0] - 10  # one sample stamped in the past
    np.savez(s / "streams" / "gripper" / "chunk_000001.npz", **g)
    rep = process_session(s, tmp_path / "ds.zarr", CFG)
    assert rep["usable_demos"] == 0
    reasons = {d["video"]: d["reason"] for d in rep["demos"]}
    assert "missing tactile stream tactile_left" in reasons["demo_000.mp4"]
    assert any("gripper: 1 samples whose time went backwards" in n for n in rep["notes"])


def test_wrong_sensor_calibration_and_no_sweep_fail_clearly(session, tmp_path):
    root, _ = session
    s = tmp_path / "s"
    shutil.copytree(root, s)
    ref = s / "calibration" / "tactile_right" / "camera_calibration" / "ref.png"
    cv2.imwrite(str(ref), 255 - cv2.imread(str(ref)))
    with pytest.raises(SessionError, match="tactile_right.*wrong sensor"):
        process_session(s, tmp_path / "ds.zarr", CFG)
    shutil.copytree(root / "calibration" / "tactile_right", s / "calibration" / "tactile_x")
    shutil.rmtree(s / "calibration" / "tactile_right")
    shutil.move(s / "calibration" / "tactile_x", s / "calibration" / "tactile_right")
    for p in (s / "latency_calibration").glob("*.mp4"):
        p.unlink()
    shutil.rmtree(s / "processed", ignore_errors=True)
    with pytest.raises(SessionError, match="no sweep video"):
        process_session(s, tmp_path / "ds.zarr", CFG)


def test_cli(processed, tmp_path):
    root, _, _, _, _ = processed
    cmd = [sys.executable, "-m", "experiments.process_session", f"session={root}"]
    cmd += [f"out={tmp_path / 'cli.zarr'}", "resolution=32", "rgb_resolution=32", "progress=false"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "usable: 2 / 5 demos (40%)" in r.stdout
    assert open_dataset(tmp_path / "cli.zarr").num_episodes == 2
    r = subprocess.run(
        cmd[:3] + [f"session={tmp_path / 'nope'}"] + cmd[4:], capture_output=True, text=True
    )
    assert r.returncode == 1 and "nope: no such session folder" in r.stderr


def test_truncated_video_is_a_reported_drop(session, tmp_path):
    root, truth = session
    s = tmp_path / "s"
    shutil.copytree(root, s)
    v = s / "videos" / "demo_002.mp4"
    v.write_bytes(v.read_bytes()[: v.stat().st_size // 2])  # a copy cut short, as by a full card
    rep = process_session(s, tmp_path / "ds.zarr", CFG)
    by = {d["video"]: d for d in rep["demos"]}
    # mp4v writes its header (moov) last: a cut copy has no creation time, and says so
    assert by["demo_002.mp4"]["reason"] == "no creation time in the video container"
    assert not by["demo_002.mp4"]["kept"] and by["demo_002.mp4"]["frames"] == 0
    # every other demo is processed as before: demo_000 kept, the rest dropped for their reasons
    assert [name for name, d in by.items() if d["kept"]] == ["demo_000.mp4"]
    assert by["demo_000.mp4"]["reason"] == "" and by["demo_000.mp4"]["frames"] == 90
    assert "tracking gap" in by["demo_001.mp4"]["reason"]
    assert "shorter than 30 frames" in by["demo_short.mp4"]["reason"]
    assert "outside the pose stream" in by["demo_late.mp4"]["reason"]
    assert open_dataset(tmp_path / "ds.zarr").num_episodes == 1
    # with its start given, the cut video reaches the decoder, which names the file
    (tmp_path / "starts.json").write_text(json.dumps({"demo_002.mp4": truth.demo_starts[2]}))
    cfg = ProcessConfig(**{**CFG.__dict__, "video_starts": str(tmp_path / "starts.json")})
    rep = process_session(s, tmp_path / "ds2.zarr", cfg)
    by = {d["video"]: d for d in rep["demos"]}
    assert by["demo_002.mp4"]["reason"] == f"{v}: cannot open the video"
    assert [name for name, d in by.items() if d["kept"]] == ["demo_000.mp4"]


def test_sub_second_video_starts_override_the_mp4_header(session, tmp_path):
    root, truth = session
    s = tmp_path / "s"
    shutil.copytree(root, s)
    shutil.rmtree(s / "processed", ignore_errors=True)
    sweep_start = truth.demo_starts[0] - 2 - 8  # the fixture's sweep: 8 s, then a 2 s pause
    starts = {"sweep.mp4": sweep_start + 0.05, "demo_000.mp4": truth.demo_starts[0] + 0.25}
    (tmp_path / "starts.json").write_text(json.dumps(starts))
    cfg = ProcessConfig(**{**CFG.__dict__, "video_starts": str(tmp_path / "starts.json")})
    rep = process_session(s, tmp_path / "ds.zarr", cfg)
    # camera times 50 ms later -> the board is 50 ms less behind them
    assert abs(rep["latency_s"] - (truth.latency - 0.05)) < 1e-3
    ep = open_dataset(tmp_path / "ds.zarr").episode(0)
    assert ep["timestamp"][0] == pytest.approx(truth.demo_starts[0] + 0.25, abs=1e-6)
    (tmp_path / "bad.json").write_text("[1, 2]")
    bad = ProcessConfig(**{**CFG.__dict__, "video_starts": str(tmp_path / "bad.json")})
    with pytest.raises(SessionError, match="bad.json"):
        process_session(s, tmp_path / "ds2.zarr", bad)
