"""Raw session -> episodes -> dataset, with a data-usability report.

For each demo video of a session (docs/design.md raw layout): frame times from the video start
(:func:`video_meta.video_start`: the GoPro timecode, to the frame, else the MP4 creation
time, to 1 s; a ``video_starts`` file wins over both) plus presentation timestamps; every
board-clock stream is moved onto the camera clock with the session's latency
(``t_cam = t_board - latency_s``); the controller pose is interpolated to each frame (linear
position, slerp rotation) and carried to the TCP with the controller -> TCP transform;
encoder readings become widths through the gripper calibration (wrap-safe) and are
interpolated; each tactile stream gives the frame nearest in time, rectified, cropped and
turned into the 3-channel representation against the sensor's reference frame; RGB is
resized. The episode is appended to the dataset store. Where each video's start came from is
recorded (``video_start_sources`` in the report and the dataset's attrs).

A demo is kept or dropped with a reason (tracking gap, pose jump, missing or gapped stream,
short video, outside the streams' time range) in ``processed/report.json``; nothing is dropped
silently. Raw files are only read; outputs go to ``<session>/processed/`` and the dataset.
Re-running is idempotent: a demo whose first timestamp and length are already in the dataset
is skipped. Memory is bounded by one demo (tactile chunks are decoded one at a time, and only
the frames a demo needs are kept, already reduced to the output resolution).
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm.auto import tqdm

from exumi_jax import geometry
from exumi_jax.data import tactile
from exumi_jax.data.latency import LatencyError, calibrate_latency
from exumi_jax.data.store import create_dataset, open_dataset
from exumi_jax.data.video_meta import (
    NoStartTime,
    VideoError,
    iter_frames,
    mp4_creation_time,
    video_start,
)
from exumi_jax.hw.as5600 import GripperCalibration
from exumi_jax.hw.controller import ControllerTransform
from exumi_jax.hw.streams import iter_video_chunk, read_npz_stream, read_video_times

__all__ = [
    "ProcessConfig",
    "SessionError",
    "DemoDropped",
    "DemoReport",
    "process_session",
    "process_demo",
    "load_latency",
    "load_video_starts",
    "format_report",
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


# -- session inputs -------------------------------------------------------------------------


def _monotonic(name: str, data: dict[str, np.ndarray], notes: list[str]) -> dict[str, np.ndarray]:
    """Remove samples whose time does not increase (reported, never silent)."""
    t = data["time"]
    keep = np.ones(len(t), bool)
    last = -np.inf
    for i, v in enumerate(t):  # a running max: a backwards jump drops until time catches up
        if v <= last:
            keep[i] = False
        else:
            last = v
    if not keep.all():
        msg = f"{name}: {int((~keep).sum())} samples whose time went backwards were removed"
        notes.append(msg)
        log.warning(msg)
    return {k: v[keep] for k, v in data.items()}


def load_video_starts(path: str | None) -> dict[str, float]:
    """``{file name: unix start s}`` from ``path`` (None: empty); SessionError when malformed."""
    if path is None:
        return {}
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
        starts = {str(k): float(v) for k, v in doc.items()}
    except (OSError, ValueError, AttributeError, TypeError) as err:
        raise SessionError(
            f"{p}: not a JSON object of video name -> start seconds ({err})"
        ) from err
    bad = [k for k, v in starts.items() if not np.isfinite(v)]
    if bad:
        raise SessionError(f"{p}: non-finite start for {bad}")
    return starts


def load_latency(
    root: Path, pose_t: np.ndarray, pose: np.ndarray, cfg: ProcessConfig,
    starts: dict[str, float] | None = None,
) -> dict:  # fmt: skip
    """The session latency: ``cfg.latency_s``, else ``processed/latency.json``, else fitted
    on ``latency_calibration/*.mp4`` (written to ``processed/latency.json`` + PNG)."""
    if cfg.latency_s is not None:
        return {"latency_s": float(cfg.latency_s), "source": "config"}
    starts = starts or {}
    cached = root / "processed" / "latency.json"
    if cached.exists():
        doc = json.loads(cached.read_text())
        return {**doc, "source": str(cached), **_cached_start_note(root, doc, cached, starts)}
    sweeps = sorted((root / "latency_calibration").glob("*.mp4"))
    if not sweeps:
        raise SessionError(
            f"{root / 'latency_calibration'}: no sweep video, and no latency_s given"
        )
    try:
        doc = calibrate_latency(
            sweeps[0], pose_t, pose, cached, axis=cfg.axis, marker_id=cfg.marker_id,
            intrinsics=cfg.intrinsics, progress=cfg.progress,
            video_start=starts.get(sweeps[0].name),
        )  # fmt: skip
    except (LatencyError, VideoError) as err:
        raise SessionError(f"latency calibration failed: {err}") from err
    if sweeps[0].name in starts:  # calibrate_latency only saw a number: say where it came from
        doc["video_start_source"] = "video_starts"
        cached.write_text(json.dumps(doc, indent=2))
    return {**doc, "source": str(sweeps[0])}


def _cached_start_note(root: Path, doc: dict, cached: Path, starts: dict[str, float]) -> dict:
    """``{"start_note": ...}`` when the cached fit used another sweep start than the sweep has
    now (a creation-time start, cached before timecodes were read; a changed video_starts
    file): the latency carries the difference into every demo. Else ``{}``."""
    name = Path(str(doc.get("video", ""))).name
    if not name or "video_start" not in doc:
        return {}
    if name in starts:
        now, source = starts[name], "video_starts"
    else:
        try:
            now, source = video_start(root / "latency_calibration" / name)
        except VideoError:
            return {}
    then = float(doc["video_start"])
    if abs(now - then) <= 1e-3:
        return {}
    msg = (
        f"{cached} was fitted with {name} starting at {then:.3f} "
        f"({doc.get('video_start_source', 'source not recorded')}), but it now starts at "
        f"{now:.3f} ({source}): the latency is off by {(now - then) * 1e3:+.0f} ms; delete "
        f"{cached} to refit"
    )
    log.warning(msg)
    return {"start_note": msg}


@dataclass
class _Tactile:
    calib: tactile.TactileCalibration
    ref_gray: np.ndarray
    chunks: list[tuple[Path, np.ndarray]]
    times: np.ndarray  # all chunks, concatenated


def _load_tactile(root: Path, side: str, cfg: ProcessConfig, notes: list[str]) -> _Tactile | None:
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


# -- the session ------------------------------------------------------------------------------


def _existing(store) -> set[tuple[float, int]]:
    if store.num_episodes == 0:
        return set()
    ts = store.array("timestamp")[:]
    ends = store.episode_ends
    starts = np.concatenate([[0], ends[:-1]])
    return {(round(float(ts[s]), 6), int(e - s)) for s, e in zip(starts, ends, strict=True)}


def _dataset_attrs(root: Path, cfg: ProcessConfig, latency: dict, streams: dict) -> dict:
    tac = {
        f"calibration_{s}": streams[f"tactile_{s}"].calib.to_attrs()
        for s in SIDES
        if streams.get(f"tactile_{s}") is not None
    }
    return {
        "source": "exumi session",
        "sessions": [str(root)],
        "process_config": asdict(cfg),
        "latency_s": latency["latency_s"],
        "tactile": {
            "representation": ["grey", "brighter", "darker"],
            "scale": cfg.tactile_scale,
            "layout": "left | right side by side, resized to resolution x resolution",
            **tac,
        },
    }


def process_session(
    session: str | os.PathLike, out: str | os.PathLike, cfg: ProcessConfig | None = None
) -> dict:
    """Process every demo of ``session`` into the dataset ``out`` (created or appended to).

    Returns the report (also written to ``<session>/processed/report.json``). Raises
    SessionError when the session as a whole is unusable (no pose stream, no latency, bad
    calibration); single demos are dropped with a reason instead.
    """
    cfg = cfg or ProcessConfig()
    root = Path(session)
    if not root.is_dir():
        raise SessionError(f"{root}: no such session folder")
    notes: list[str] = []
    try:
        pose = _monotonic("pose", read_npz_stream(root / "streams" / "pose"), notes)
    except (FileNotFoundError, ValueError) as err:
        raise SessionError(f"pose stream unusable: {err}") from err
    streams: dict = {"pose": pose}
    try:
        streams["gripper"] = _monotonic(
            "gripper", read_npz_stream(root / "streams" / "gripper"), notes
        )
    except FileNotFoundError:
        notes.append("no gripper stream: every demo is dropped")
    for side in SIDES:
        streams[f"tactile_{side}"] = _load_tactile(root, side, cfg, notes)
        if streams[f"tactile_{side}"] is None:
            notes.append(f"no tactile_{side} stream: every demo is dropped")
    gpath = root / "calibration" / "gripper.json"
    if not gpath.exists():
        raise SessionError(f"{gpath}: missing gripper calibration")
    calib = GripperCalibration.from_json(gpath)
    cpath = root / "calibration" / "controller.json"
    if cpath.exists():
        ctrl_tf = ControllerTransform.from_json(cpath)
    else:
        ctrl_tf = ControllerTransform.reference()
        notes.append(f"{cpath} missing: the reference device's controller->TCP transform is used")
    starts = load_video_starts(cfg.video_starts)
    latency = load_latency(root, pose["time"], pose["pose"], cfg, starts)
    if "start_note" in latency:
        notes.append(latency["start_note"])

    out = Path(out)
    store = (
        open_dataset(out, "a")
        if out.exists()
        else create_dataset(out, attrs=_dataset_attrs(root, cfg, latency, streams))
    )
    existing = _existing(store)
    videos = sorted((root / "videos").glob("*.mp4"))
    demos: list[DemoReport] = []
    for video in tqdm(videos, desc="demos", unit="demo", disable=not cfg.progress):
        rep = DemoReport(video.name, kept=False)
        try:
            ep = process_demo(
                video, streams, latency["latency_s"], calib, ctrl_tf, cfg, existing, rep, starts
            )
            if ep is None:
                rep.kept, rep.reason = True, rep.reason or "already in the dataset"
            else:
                rep.episode = store.append_episode(ep)
                rep.kept = True
                existing.add((round(float(ep["timestamp"][0]), 6), len(ep["timestamp"])))
        except (DemoDropped, VideoError) as err:
            rep.reason = str(err)
        demos.append(rep)
    start_sources = _start_sources(demos, latency)
    _note_mixed_starts(start_sources, notes)
    sources = list(store.attrs.get("sessions", []))
    if str(root) not in sources:
        store.set_attrs(sessions=sources + [str(root)])
    # provenance: where each stored episode's (and the latency sweep's) start came from
    dropped = {d.video for d in demos if not d.kept}
    stored = dict(store.attrs.get("video_start_sources", {}))
    here = {k: v for k, v in start_sources.items() if k not in dropped}
    stored[str(root)] = {**stored.get(str(root), {}), **here}
    store.set_attrs(video_start_sources=stored)
    store.close()

    kept = [d for d in demos if d.kept]
    total_frames = sum(d.frames for d in demos)
    report = {
        "session": str(root),
        "dataset": str(out),
        "latency_s": latency["latency_s"],
        "latency_source": latency.get("source"),
        "video_start_sources": start_sources,
        "demos": [asdict(d) for d in demos],
        "usable_demos": len(kept),
        "total_demos": len(demos),
        "usable_share": len(kept) / len(demos) if demos else 0.0,
        "usable_frames": sum(d.frames for d in kept),
        "total_frames": total_frames,
        "usable_frame_share": sum(d.frames for d in kept) / total_frames if total_frames else 0.0,
        "notes": notes,
    }
    proc = root / "processed"
    proc.mkdir(exist_ok=True)
    (proc / "report.json").write_text(json.dumps(report, indent=2))
    return report


def _start_sources(demos: list[DemoReport], latency: dict) -> dict[str, str]:
    """``{video file name: start source}``: the latency sweep (when a fit is used) and every
    demo whose start was resolved."""
    out = {}
    if latency.get("video_start_source") and latency.get("video"):
        out[Path(str(latency["video"])).name] = str(latency["video_start_source"])
    out.update({d.video: d.start_source for d in demos if d.start_source is not None})
    return out


def _note_mixed_starts(start_sources: dict[str, str], notes: list[str]) -> None:
    """Creation-time starts (1 s) beside sub-second ones: the latency cannot absorb the
    difference, which varies per video."""
    coarse = sorted(k for k, v in start_sources.items() if v == "creation_time")
    if coarse and len(coarse) < len(start_sources):
        msg = (
            f"video starts from mixed sources: {', '.join(coarse)} from the MP4 creation time "
            f"(1 s resolution), the others finer; give their starts in video_starts="
        )
        notes.append(msg)
        log.warning(msg)


def format_report(report: dict) -> str:
    """The report as a table (one row per demo) and the usability summary."""
    rows = [f"{'demo':24s} {'kept':5s} {'frames':>6s} {'s':>6s}  reason"]
    for d in report["demos"]:
        rows.append(
            f"{d['video']:24s} {'yes' if d['kept'] else 'NO':5s} {d['frames']:6d} "
            f"{d['seconds']:6.1f}  {d['reason']}"
        )
    rows.append(
        f"usable: {report['usable_demos']} / {report['total_demos']} demos "
        f"({report['usable_share']:.0%}), {report['usable_frames']} / {report['total_frames']} "
        f"frames ({report['usable_frame_share']:.0%}); latency {report['latency_s'] * 1e3:.2f} ms"
    )
    counts: dict[str, int] = {}
    for v in report.get("video_start_sources", {}).values():
        counts[v] = counts.get(v, 0) + 1
    if counts:
        rows.append("video starts: " + ", ".join(f"{n} {k}" for k, n in sorted(counts.items())))
    rows += [f"note: {n}" for n in report["notes"]]
    return "\n".join(rows)
