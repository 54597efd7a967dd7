"""A synthetic raw session with known ground truth: the end-to-end fixture for processing.

Written in the raw session layout of docs/design.md, as the recorder and the GoPro would leave it:
an ArUco sweep in ``latency_calibration/``, demo videos in ``videos/`` (MP4 creation time =
their start, camera clock), and on the board clock, ``latency`` seconds late: the AR
controller poses, the AS5600 readings (crossing the 4095 -> 0 wrap), and both tactile
cameras (real 9DTact reference frame, pressed when the gripper closes), plus the calibrations.

Ground truth is analytic: the TCP pose and width are smooth functions of camera time, so the
test compares what processing recovers with :meth:`SessionTruth.tcp` / ``width`` at the
dataset's timestamps. Faults can be injected per demo (a tracking gap, a short video, a video
outside the pose stream) to test the usability report.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from exumi_jax import geometry
from exumi_jax.assets import SENSOR_LEFT
from exumi_jax.data.raw.video_meta import set_mp4_creation_time
from exumi_jax.hw.as5600 import FULL_TURN, GripperCalibration
from exumi_jax.hw.controller import ControllerTransform
from exumi_jax.hw.streams import NpzChunkWriter, VideoChunkWriter
from exumi_jax.sim.synthetic_sweep import (
    ArucoSweepConfig,
    board_times,
    render_sweep_video,
    sweep_motion,
)

__all__ = ["SessionConfig", "SessionTruth", "make_session"]

RAW_AT_11CM = 3600.0  # the encoder model: raw = 3600 + 95 counts per cm closed (wraps at 2.9 cm)
COUNTS_PER_M = 9500.0


@dataclass
class SessionConfig:
    """Times in s (integers where an MP4 header must hold them), sizes in px, motion in m."""

    start: int = 1_765_000_000
    latency: float = 0.0873
    sweep_seconds: int = 8
    demos: int = 3
    demo_seconds: int = 3
    pause_seconds: int = 2
    fps: float = 30.0  # GoPro
    video_size: tuple[int, int] = (320, 240)  # (w, h)
    tactile_fps: float = 30.0
    pose_hz: float = 72.0
    gripper_hz: float = 60.0
    pose_noise: float = 0.0005
    chunk_s: float = 2.0
    tracking_gap_demo: int | None = None  # AR poses missing for 0.5 s in this demo
    short_demo: bool = False  # an extra demo video of 10 frames
    late_demo: bool = False  # an extra demo video after the streams end
    seed: int = 0


@dataclass
class SessionTruth:
    latency: float
    demo_starts: list[int]
    videos: list[str] = field(default_factory=list)
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))

    @staticmethod
    def tcp(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP ``(pos (N, 3) m, rotvec (N, 3))`` in the AR world at camera times ``t``."""
        t = np.asarray(t, np.float64) % 1000.0
        pos = np.stack(
            [0.1 * np.sin(0.9 * t), 0.3 + 0.05 * np.sin(1.3 * t + 1), 0.2 + 0.03 * np.sin(2.1 * t)],
            -1,
        )
        rv = np.stack([0.3 * np.sin(0.7 * t), 0.2 * np.sin(1.1 * t + 2), 0.5 * np.sin(0.5 * t)], -1)
        return pos, rv

    @staticmethod
    def width(t: np.ndarray) -> np.ndarray:
        """Gripper width (m) at camera times ``t``: 2 cm .. 9 cm."""
        return 0.055 + 0.035 * np.sin(2 * np.pi * 0.4 * (np.asarray(t, np.float64) % 1000.0))

    @staticmethod
    def contact(t: np.ndarray) -> np.ndarray:
        """Press strength in [0, 1]: the pads touch the object below 4 cm."""
        return np.clip((0.04 - SessionTruth.width(t)) / 0.015, 0.0, 1.0)


def _demo_frame(w: int, h: int, x: float, rng: np.random.Generator) -> np.ndarray:
    img = np.full((h, w, 3), 90, np.uint8)
    img[:, : w // 2, 2] = 220  # left half red (BGR): catches an RGB/BGR mix-up downstream
    cx = int(w / 2 + 600 * x)
    cv2.circle(img, (cx, h // 2), 12, (255, 255, 255), -1)
    return np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)


def _write_video(path: Path, start: int, n: int, cfg: SessionConfig, rng) -> None:
    w, h = cfg.video_size
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), cfg.fps, (w, h))
    t = start + np.arange(n) / cfg.fps
    xs = SessionTruth.tcp(t)[0][:, 0]
    for x in xs:
        vw.write(_demo_frame(w, h, float(x), rng))
    vw.release()
    set_mp4_creation_time(path, start)


def make_session(root: str | Path, cfg: SessionConfig | None = None) -> SessionTruth:
    """Write a raw session into the new folder ``root``; returns the ground truth."""
    cfg = cfg or SessionConfig()
    root = Path(root)
    if root.exists():
        raise FileExistsError(f"{root} exists")
    rng = np.random.default_rng(cfg.seed)
    for sub in ("calibration", "latency_calibration", "videos", "streams"):
        (root / sub).mkdir(parents=True)
    x_tf = ControllerTransform.reference()
    x_inv = geometry.invert_pose_mat(x_tf.T_ctrl_tcp)

    # -- calibrations, as the recorder copies them in -------------------------------------
    points = [
        (w / 100, (RAW_AT_11CM + COUNTS_PER_M * (0.11 - w / 100)) % FULL_TURN)
        for w in range(11, 0, -1)
    ]
    GripperCalibration.from_points(points, {"device": "synthetic"}).to_json(
        root / "calibration" / "gripper.json"
    )
    for side in ("left", "right"):
        shutil.copytree(SENSOR_LEFT, root / "calibration" / f"tactile_{side}")
    x_tf.to_json(root / "calibration" / "controller.json")

    # -- camera side: sweep + demo videos ---------------------------------------------------
    sweep_start = cfg.start + 1
    sweep = ArucoSweepConfig(
        seconds=cfg.sweep_seconds, fps=cfg.fps, width=cfg.video_size[0], height=cfg.video_size[1],
        start=sweep_start, latency=cfg.latency, px_per_m=900.0, seed=cfg.seed,
    )  # fmt: skip
    x_sweep = sweep_motion(sweep)
    render_sweep_video(root / "latency_calibration" / "sweep.mp4", sweep, x_sweep)
    t_first_demo = sweep_start + cfg.sweep_seconds + cfg.pause_seconds
    starts = [t_first_demo + k * (cfg.demo_seconds + cfg.pause_seconds) for k in range(cfg.demos)]
    truth = SessionTruth(cfg.latency, list(starts), transform=x_tf.T_ctrl_tcp)
    n_demo = int(cfg.demo_seconds * cfg.fps)
    for k, s0 in enumerate(starts):
        name = f"demo_{k:03d}.mp4"
        _write_video(root / "videos" / name, s0, n_demo, cfg, rng)
        truth.videos.append(name)
    t_end = starts[-1] + cfg.demo_seconds + 1.0
    if cfg.short_demo:
        s0 = int(t_end)
        _write_video(root / "videos" / "demo_short.mp4", s0, 10, cfg, rng)
        truth.videos.append("demo_short.mp4")
        truth.demo_starts.append(s0)
        t_end = s0 + 1.0
    if cfg.late_demo:
        s0 = int(t_end) + 30
        _write_video(root / "videos" / "demo_late.mp4", s0, n_demo, cfg, rng)
        truth.videos.append("demo_late.mp4")
        truth.demo_starts.append(s0)

    # -- board side: AR poses, encoder, tactile cameras (stamped latency late) --------------
    streams = root / "streams"
    t0b, t1b = cfg.start + cfg.latency, t_end + cfg.latency
    tb = board_times(t0b, t1b, cfg.pose_hz, 0.001, rng)
    if cfg.tracking_gap_demo is not None:
        g0 = starts[cfg.tracking_gap_demo] + 1.0 + cfg.latency
        tb = tb[(tb < g0) | (tb > g0 + 0.5)]
    te = tb - cfg.latency
    pos, rv = SessionTruth.tcp(te)
    tcp = geometry.pose_to_mat(pos, geometry.rotvec_to_quat(rv))
    ctrl = tcp @ x_inv
    in_sweep = (te >= sweep_start - 1) & (te <= sweep_start + cfg.sweep_seconds + 1)
    ctrl[in_sweep] = np.eye(4)
    ctrl[in_sweep, 0, 3] = x_sweep(te[in_sweep])
    ctrl[in_sweep, 2, 3] = 1.2
    cp, cq = geometry.mat_to_pose(ctrl)
    cp = cp + rng.normal(0, cfg.pose_noise, cp.shape)
    pw = NpzChunkWriter(
        streams / "pose",
        {"time": np.float64, "pose": np.float64, "recording": np.bool_},
        cfg.chunk_s,
    )
    for t, p, q in zip(tb, cp, cq, strict=True):
        pw.append(time=t, pose=np.concatenate([p, q]), recording=True)
    pw.close()

    tg = board_times(t0b, t1b, cfg.gripper_hz, 0.0005, rng)
    raw = RAW_AT_11CM + COUNTS_PER_M * (0.11 - SessionTruth.width(tg - cfg.latency))
    raw = np.round(raw + rng.normal(0, 1.0, raw.shape)).astype(np.int64) % FULL_TURN
    gw = NpzChunkWriter(streams / "gripper", {"time": np.float64, "raw": np.uint16}, cfg.chunk_s)
    for t, r in zip(tg, raw, strict=True):
        gw.append(time=t, raw=r)
    gw.close()

    ref = cv2.imread(str(SENSOR_LEFT / "camera_calibration" / "ref.png")).astype(np.float32)
    press = cv2.imread(str(SENSOR_LEFT / "camera_calibration" / "sample.png")).astype(np.float32)
    for k, side in enumerate(("left", "right")):
        tt = board_times(t0b + 0.013 * k, t1b, cfg.tactile_fps, 0.001, rng)
        vw = VideoChunkWriter(streams / f"tactile_{side}", cfg.tactile_fps, cfg.chunk_s)
        for t in tt:
            c = float(SessionTruth.contact(t - cfg.latency))
            vw.append(np.clip(ref + c * (press - ref), 0, 255).astype(np.uint8), t)
        vw.close()

    doc = {
        "format": "exumi-raw-session/1",
        "recorder_version": "synthetic",
        "status": "stopped",
        "device": {"synthetic": asdict(cfg)},
        "start_time": t0b,
        "stop_time": t1b,
        "streams": {},
        "faults": [],
    }
    (root / "session.json").write_text(json.dumps(doc, indent=2, default=str))
    return truth
