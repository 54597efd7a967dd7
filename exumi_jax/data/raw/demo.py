"""One demo video of a raw session -> one episode (or a reason to drop it).

The video's frame times come from its start (GoPro timecode, MP4 creation time, or a
``video_starts`` entry) plus presentation timestamps; the board-clock streams are moved onto
the camera clock with the session latency; the controller pose is interpolated to each frame
and carried to the TCP; encoder readings become widths; each tactile stream gives the frame
nearest in time, rectified, cropped and turned into the 3-channel representation. Every way a
demo can be unusable raises :class:`DemoDropped` with the reason the report shows.
:mod:`exumi_jax.data.raw.session` runs this over a session and writes the dataset.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from exumi_jax import geometry
from exumi_jax.data import tactile
from exumi_jax.data.raw.video_meta import (
    NoStartTime,
    VideoError,
    iter_frames,
    mp4_creation_time,
    video_start,
)
from exumi_jax.hw.as5600 import GripperCalibration
from exumi_jax.hw.controller import ControllerTransform
from exumi_jax.hw.streams import iter_video_chunk, read_video_times

__all__ = [
    "ProcessConfig",
    "SessionError",
    "DemoDropped",
    "DemoReport",
    "SIDES",
    "load_tactile",
    "process_demo",
]

log = logging.getLogger(__name__)
SIDES = ("left", "right")


class SessionError(ValueError):
    """The session cannot be processed at all (the message names the file at fault)."""


class DemoDropped(Exception):
    """One demo is not usable; ``str(err)`` is the reason written to the report."""


@dataclass
class ProcessConfig:
    """Processing options. Times in s, speeds in m/s and deg/s, sizes in px."""

    resolution: int = 224  # tactile_combined side (even: two pads side by side)
    rgb_resolution: int = 224
    latency_s: float | None = None  # None: processed/latency.json, else fit the sweep video
    min_frames: int = 30  # a demo video shorter than this is dropped
    max_pose_gap_s: float = 0.1  # longest AR tracking gap inside a demo
    max_speed: float = 3.0  # m/s between consecutive AR samples; faster is a pose jump
    max_angular_speed: float = 1080.0  # deg/s
    max_gripper_gap_s: float = 0.2
    max_tactile_gap_s: float = 0.1  # nearest tactile frame must be this close to the frame
    tactile_scale: float = 7.0
    reference_mismatch: float = 40.0  # grey levels: stream vs calibration reference (wrong sensor)
    marker_id: int | None = None
    axis: str = "x"
    intrinsics: str | None = None
    # JSON {video file name: unix start s}: video starts (a QR time sync...) that win over
    # the file's own (its GoPro timecode, else its MP4 creation time, 1 s resolution)
    video_starts: str | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        if self.resolution % 2:
            raise ValueError(
                f"resolution must be even (two pads side by side), got {self.resolution}"
            )
        if self.min_frames < 2:
            raise ValueError("min_frames must be >= 2")


@dataclass
class DemoReport:
    video: str
    kept: bool
    reason: str = ""
    frames: int = 0
    episode: int | None = None
    start: float | None = None
    start_source: str | None = None  # "timecode", "creation_time" or "video_starts"
    seconds: float = 0.0
    out_of_range_widths: int = 0


@dataclass
class _Tactile:
    calib: tactile.TactileCalibration
    ref_gray: np.ndarray
    chunks: list[tuple[Path, np.ndarray]]
    times: np.ndarray  # all chunks, concatenated


def load_tactile(root: Path, side: str, cfg: ProcessConfig, notes: list[str]) -> _Tactile | None:
    cal_dir = root / "calibration" / f"tactile_{side}"
    stream = root / "streams" / f"tactile_{side}"
    chunks = read_video_times(stream)
    if not chunks:
        return None
    try:
        calib = tactile.load_calibration(cal_dir)
        ref_gray = calib.reference_gray()
    except (FileNotFoundError, ValueError) as err:
        raise SessionError(f"{cal_dir}: unusable tactile calibration ({err})") from err
    # the first frames of the stream must look like this sensor's reference (wrong sensor?)
    try:
        _, frame = next(iter_video_chunk(*chunks[0]))
    except (StopIteration, ValueError) as err:
        raise SessionError(f"{chunks[0][0]}: cannot decode the tactile video") from err
    if frame.shape[:2] != calib.row_index.shape:
        raise SessionError(
            f"{chunks[0][0]}: frames are {frame.shape[1]}x{frame.shape[0]} but the calibration "
            f"in {cal_dir} is for {calib.row_index.shape[1]}x{calib.row_index.shape[0]}"
        )
    diff = float(np.abs(frame.astype(np.float32) - calib.ref_raw.astype(np.float32)).mean())
    if diff > cfg.reference_mismatch:
        raise SessionError(
            f"{cal_dir}: its reference frame differs from the {side} stream by {diff:.0f} grey "
            f"levels on average: a calibration for the wrong sensor (or swapped sides?)"
        )
    t = np.concatenate([c[1] for c in chunks])
    if np.any(np.diff(t) <= 0):
        i = int(np.argmax(np.diff(t) <= 0)) + 1
        raise SessionError(f"{stream}: frame times go backwards at frame {i}")
    return _Tactile(calib, ref_gray, chunks, t)


# -- one demo -------------------------------------------------------------------------------


def _check_stream_window(name: str, t: np.ndarray, q0: float, q1: float, max_gap: float) -> None:
    if len(t) == 0 or q0 < t[0] or q1 > t[-1]:
        span = f"[{t[0]:.2f}, {t[-1]:.2f}]" if len(t) else "(empty)"
        raise DemoDropped(
            f"outside the {name} stream's time range (demo [{q0:.2f}, {q1:.2f}], stream {span})"
        )
    i0, i1 = np.searchsorted(t, q0, "right") - 1, np.searchsorted(t, q1, "left")
    gaps = np.diff(t[i0 : i1 + 1])
    if len(gaps) and gaps.max() > max_gap:
        k = int(np.argmax(gaps))
        label = "tracking" if name == "pose" else name
        raise DemoDropped(
            f"{label} gap of {gaps[k]:.2f} s at {t[i0 + k] - q0:.2f} s into the demo "
            f"(limit {max_gap} s)"
        )


def _check_pose_jumps(t: np.ndarray, pose: np.ndarray, q0: float, q1: float, cfg) -> None:
    i0, i1 = np.searchsorted(t, q0, "right") - 1, np.searchsorted(t, q1, "left")
    tt, pp = t[i0 : i1 + 1], pose[i0 : i1 + 1]
    dt = np.diff(tt)
    speed = np.linalg.norm(np.diff(pp[:, :3], axis=0), axis=1) / dt
    q = geometry.quat_continuity(pp[:, 3:])
    ang = 2 * np.arccos(np.clip(np.abs(np.sum(q[1:] * q[:-1], axis=1)), 0, 1))
    omega = np.rad2deg(ang) / dt
    if len(speed) and (speed.max() > cfg.max_speed or omega.max() > cfg.max_angular_speed):
        k = int(np.argmax(np.maximum(speed / cfg.max_speed, omega / cfg.max_angular_speed)))
        raise DemoDropped(
            f"pose jump at {tt[k] - q0:.2f} s into the demo ({speed[k]:.1f} m/s, "
            f"{omega[k]:.0f} deg/s)"
        )


def _tactile_frames(tac: _Tactile, need: np.ndarray, cfg: ProcessConfig) -> dict[int, np.ndarray]:
    """Decode the frames with global indices ``need``; each becomes the pad's half of
    ``tactile_combined``: representation, resized to ``(res, res / 2)``. Resizing each half
    with INTER_AREA equals resizing the side-by-side pair, as the seam falls on a pixel edge."""
    out: dict[int, np.ndarray] = {}
    want = set(int(i) for i in need)
    half = (cfg.resolution // 2, cfg.resolution)  # (w, h) for cv2
    base = 0
    for mp4, times in tac.chunks:
        lo, hi = base, base + len(times)
        if any(lo <= i < hi for i in want):
            try:
                for j, (_, frame) in enumerate(iter_video_chunk(mp4, times)):
                    if lo + j in want:
                        grey = tactile.to_gray(tactile.rectify_crop(frame, tac.calib))
                        rep = tactile.representation(grey, tac.ref_gray, cfg.tactile_scale)
                        out[lo + j] = cv2.resize(rep, half, interpolation=cv2.INTER_AREA)
            except ValueError as err:  # frame/time count mismatch, named by the reader
                raise SessionError(str(err)) from err
        base = hi
    return out


def process_demo(
    video: Path,
    streams: dict,
    latency: float,
    calib: GripperCalibration,
    ctrl_tf: ControllerTransform,
    cfg: ProcessConfig,
    existing: set[tuple[float, int]],
    report: DemoReport,
    starts: dict[str, float] | None = None,
) -> dict[str, np.ndarray] | None:
    """One demo -> an episode dict, or raises DemoDropped. None when already in the dataset.

    The video's start is ``starts[video.name]`` when given, else :func:`video_start`'s (its
    timecode, else its creation time); ``report.start_source`` says which.
    """
    start = (starts or {}).get(video.name)
    if start is not None:
        report.start_source = "video_starts"
    else:
        try:
            start, report.start_source = video_start(video)
        except NoStartTime as err:
            raise DemoDropped("no creation time in the video container") from err
    pts, rgb = [], []
    size = (cfg.rgb_resolution, cfg.rgb_resolution)
    try:
        for t, frame in iter_frames(video):
            pts.append(t)
            small = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
            rgb.append(cv2.cvtColor(small, cv2.COLOR_BGR2RGB))
    except VideoError as err:
        raise DemoDropped(str(err)) from err
    t_cam = start + np.asarray(pts, np.float64)
    report.frames, report.start = len(t_cam), float(t_cam[0])
    report.seconds = float(t_cam[-1] - t_cam[0])
    if len(t_cam) < cfg.min_frames:
        raise DemoDropped(f"video shorter than {cfg.min_frames} frames ({len(t_cam)})")
    if np.any(np.diff(t_cam) <= 0):
        raise DemoDropped("video presentation times do not increase")
    if (round(float(t_cam[0]), 6), len(t_cam)) in existing:
        return None
    if report.start_source == "timecode":
        # a dataset written before timecodes were read holds it at its creation-time start
        old = float(mp4_creation_time(video) + pts[0])
        if (round(old, 6), len(t_cam)) in existing:
            report.start, report.start_source = old, "creation_time"
            report.reason = "already in the dataset (stored with its creation-time start)"
            return None
    tb = t_cam + latency  # the board's clock at each video frame
    q0, q1 = float(tb[0]), float(tb[-1])

    pose_t, pose = streams["pose"]["time"], streams["pose"]["pose"]
    _check_stream_window("pose", pose_t, q0, q1, cfg.max_pose_gap_s)
    _check_pose_jumps(pose_t, pose, q0, q1, cfg)
    pos, quat = geometry.interpolate_poses(pose_t, pose[:, :3], pose[:, 3:], tb)
    tcp = ctrl_tf.apply(np.concatenate([pos, quat], 1))
    if "gripper" not in streams:
        raise DemoDropped("missing gripper stream")
    g = streams["gripper"]
    _check_stream_window("gripper", g["time"], q0, q1, cfg.max_gripper_gap_s)
    widths, flagged = calib.width_flagged(g["raw"].astype(np.float64))
    sel = (g["time"] >= q0 - 1) & (g["time"] <= q1 + 1)
    report.out_of_range_widths = int(flagged[sel].sum())
    width = np.interp(tb, g["time"], widths)

    halves = []
    for side in SIDES:
        tac = streams.get(f"tactile_{side}")
        if tac is None:
            raise DemoDropped(f"missing tactile stream tactile_{side}")
        _check_stream_window(f"tactile_{side}", tac.times, q0, q1, cfg.max_tactile_gap_s)
        j = np.clip(np.searchsorted(tac.times, tb), 1, len(tac.times) - 1)
        j = np.where(np.abs(tac.times[j - 1] - tb) <= np.abs(tac.times[j] - tb), j - 1, j)
        frames = _tactile_frames(tac, np.unique(j), cfg)
        halves.append([frames[int(i)] for i in j])
    combined = np.stack([tactile.combine(a, b) for a, b in zip(*halves, strict=True)])
    return {
        "camera0_rgb": np.stack(rgb),
        "tactile_combined": combined,
        "robot0_eef_pos": tcp[:, :3].astype(np.float32),
        "robot0_eef_rot_axis_angle": geometry.quat_to_rotvec(tcp[:, 3:]).astype(np.float32),
        "robot0_gripper_width": width[:, None].astype(np.float32),
        "timestamp": t_cam,
    }
