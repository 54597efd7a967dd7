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
is skipped. One demo's processing is :mod:`exumi_jax.data.raw.demo`. Memory is bounded by one demo (tactile chunks are decoded one at a time, and only
the frames a demo needs are kept, already reduced to the output resolution).
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from exumi_jax.data.raw.demo import (
    SIDES,
    DemoDropped,
    DemoReport,
    ProcessConfig,
    SessionError,
    load_tactile,
    process_demo,
)
from exumi_jax.data.raw.latency import LatencyError, calibrate_latency
from exumi_jax.data.raw.video_meta import VideoError, video_start
from exumi_jax.data.store import create_dataset, open_dataset
from exumi_jax.hw.as5600 import GripperCalibration
from exumi_jax.hw.controller import ControllerTransform
from exumi_jax.hw.streams import read_npz_stream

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
    proc = root / "processed"
    if not os.access(proc if proc.is_dir() else root, os.W_OK | os.X_OK):
        # checked first: otherwise the whole dataset is written before the report fails
        raise SessionError(
            f"{proc if proc.is_dir() else root} is not writable: process_session keeps its "
            f"report (and the fitted latency) in {proc}; make it writable (the raw streams and "
            "videos are only read)"
        )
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
        streams[f"tactile_{side}"] = load_tactile(root, side, cfg, notes)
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
    if "fps" not in store.attrs and store.num_episodes:  # readers (and the UMI export) want it
        store.set_attrs(fps=_frame_rate(store))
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


def _frame_rate(store) -> float:
    """Frames per second of the first episode: the inverse of its median frame interval."""
    s, e = store.episode_bounds(0)
    dt = np.diff(store.array("timestamp")[s:e])
    return round(float(1.0 / np.median(dt)), 3)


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
