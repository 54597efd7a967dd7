"""Automatic AR-to-camera latency calibration from an ArUco sweep video.

The user sweeps the gripper left and right in front of a printed ArUco marker. The marker's
horizontal track in the video (camera clock) and the AR pose's horizontal axis (board clock)
are the same motion, shifted by the latency d: the board stamps an event d seconds after the
camera sees it, so ``ar(t + d) ~ cam(t)`` and ``latency_s = +d``.

:func:`estimate_latency` minimises the MSE of the two z-scored signals over d (z-scoring on
the overlap for each d makes the fit scale-free; both signs are tried, since the mounting
decides whether camera-x and AR-x point the same way). The search is the paper's coarse to
fine one: split ``[d_min, d_max]`` into M, keep the neighbourhood of the best, repeat until
the range is below ``tol`` (0.1 ms). The first level's step is at most one video frame, so a
narrow optimum cannot fall between grid points, and the range widens by itself when the best
lies at an edge: no hand-given initial offset.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm.auto import tqdm

from exumi_jax import viz
from exumi_jax.data.raw.video_meta import NoStartTime, VideoError, iter_frames
from exumi_jax.data.raw.video_meta import video_start as resolve_video_start

__all__ = [
    "LatencyError",
    "MarkerTrack",
    "LatencyFit",
    "load_fisheye_intrinsics",
    "track_marker",
    "estimate_latency",
    "calibrate_latency",
    "latency_figure",
    "AXES",
]

log = logging.getLogger(__name__)
AXES = {"x": 0, "y": 1, "z": 2}


class LatencyError(ValueError):
    """The calibration cannot give a trustworthy latency; the message says why."""


@dataclass
class MarkerTrack:
    """The marker's horizontal position per detected frame.

    ``times`` (M,) s on the camera clock (video start + presentation time); ``x`` (M,) in
    pixels (no intrinsics) or metres (marker position in the camera frame, with intrinsics).
    """

    times: np.ndarray
    x: np.ndarray
    frames: int
    marker_id: int | None
    units: str
    fps: float
    video_start: float  # unix s of the first frame's presentation time 0
    video_start_source: str = "given"  # or "timecode" / "creation_time" (video_meta.video_start)


@dataclass
class LatencyFit:
    latency_s: float
    mse: float
    correlation: float
    sign: int  # +1: camera-x and AR-x move together; -1: opposite
    overlap: int  # camera samples inside the AR time range at the fit
    search_range: tuple[float, float]
    evaluations: int
    coarse: dict = field(default_factory=dict)  # the first level's grid and costs (plot)


def load_fisheye_intrinsics(
    path: str | os.PathLike, frame_size: tuple[int, int] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(K (3, 3), D (4, 1))`` from a GoPro fisheye JSON (UMI ecosystem format), with K scaled
    to ``frame_size`` ``(w, h)`` when the video is not at the calibrated resolution."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
        if doc.get("intrinsic_type", "FISHEYE") != "FISHEYE":
            raise ValueError(f"intrinsic_type {doc['intrinsic_type']!r} is not FISHEYE")
        i = doc["intrinsics"]
        f, cx, cy = i["focal_length"], i["principal_pt_x"], i["principal_pt_y"]
        d = np.array([[i[f"radial_distortion_{k}"]] for k in range(1, 5)], np.float64)
        w, h = doc["image_width"], doc["image_height"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise LatencyError(f"{p}: not a fisheye intrinsics file ({err})") from err
    k = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]], np.float64)
    if frame_size is not None and tuple(frame_size) != (w, h):
        sx, sy = frame_size[0] / w, frame_size[1] / h
        k[0] *= sx
        k[1] *= sy
    return k, d


def _marker_x(
    corners: np.ndarray, size: float, intr: tuple[np.ndarray, np.ndarray] | None
) -> float:
    """Horizontal marker position: image centre x (px), or camera-frame x (m) via PnP."""
    if intr is None:
        return float(corners.reshape(4, 2)[:, 0].mean())
    k, d = intr
    norm = cv2.fisheye.undistortPoints(corners.reshape(1, 4, 2).astype(np.float64), k, d)
    half = size / 2
    obj = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
    ok, _, tvec = cv2.solvePnP(
        obj, norm.reshape(4, 2), np.eye(3), None, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    return float(tvec[0, 0]) if ok else math.nan


def track_marker(
    video: str | os.PathLike,
    video_start: float | None = None,
    marker_id: int | None = None,
    dictionary: str = "DICT_4X4_50",
    intrinsics: str | os.PathLike | None = None,
    marker_size: float = 0.06,
    progress: bool = True,
) -> MarkerTrack:
    """Detect the marker in every frame of ``video``. ``marker_id=None`` takes the id seen most
    often. ``video_start`` (unix s) defaults to :func:`video_meta.video_start`: the GoPro
    timecode (frame-accurate) when the file has one, else the MP4 creation time (UTC, 1 s)."""
    source = "given"
    if video_start is None:
        try:
            video_start, source = resolve_video_start(video)
        except NoStartTime as err:
            raise LatencyError(
                f"{video}: no creation time in the container; pass video_start=UNIX_SECONDS"
            ) from err
    if not hasattr(cv2.aruco, dictionary):
        raise LatencyError(f"unknown ArUco dictionary {dictionary!r}")
    det = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)),
        cv2.aruco.DetectorParameters(),
    )
    cap = cv2.VideoCapture(str(video))
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    cap.release()
    intr = None if intrinsics is None else load_fisheye_intrinsics(intrinsics, size)
    seen: dict[int, list[tuple[float, np.ndarray]]] = {}
    frames = 0
    try:
        for t, frame in tqdm(
            iter_frames(video), total=total, disable=not progress, desc="marker", unit="frame"
        ):
            frames += 1
            grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
            corners, ids, _ = det.detectMarkers(grey)
            if ids is None:
                continue
            for c, i in zip(corners, ids.ravel(), strict=True):
                if marker_id is None or int(i) == marker_id:
                    seen.setdefault(int(i), []).append((t, c))
    except VideoError as err:
        raise LatencyError(str(err)) from err
    if marker_id is None and seen:
        marker_id = Counter({k: len(v) for k, v in seen.items()}).most_common(1)[0][0]
    hits = seen.get(marker_id, []) if marker_id is not None else []
    times = np.array([video_start + t for t, _ in hits], np.float64)
    x = np.array([_marker_x(c, marker_size, intr) for _, c in hits], np.float64)
    keep = np.isfinite(x)
    return MarkerTrack(
        times[keep], x[keep], frames, marker_id, "m" if intr else "px", fps or math.nan,
        video_start, source,
    )  # fmt: skip


def _zscore(v: np.ndarray) -> np.ndarray:
    s = v.std()
    return (v - v.mean()) / s if s > 0 else v * 0.0


def _cost(
    d: float, cam_t: np.ndarray, cam_z: np.ndarray, ar_t: np.ndarray, ar_x: np.ndarray, min_n: int
) -> tuple[float, int, int]:
    """``(mse, sign, overlap)`` of the z-scored signals with the AR signal shifted by d."""
    q = cam_t + d
    ok = (q >= ar_t[0]) & (q <= ar_t[-1])
    n = int(ok.sum())
    if n < min_n:
        return math.inf, 1, n
    a = _zscore(np.interp(q[ok], ar_t, ar_x))
    c = _zscore(cam_z[ok])
    pos, neg = float(np.mean((c - a) ** 2)), float(np.mean((c + a) ** 2))
    return (pos, 1, n) if pos <= neg else (neg, -1, n)


def estimate_latency(
    cam_t: np.ndarray,
    cam_x: np.ndarray,
    ar_t: np.ndarray,
    ar_x: np.ndarray,
    d_min: float = -3.0,
    d_max: float = 3.0,
    splits: int = 10,
    tol: float = 1e-4,
    max_abs: float = 60.0,
    min_overlap: float = 0.5,
    accept_correlation: float = 0.97,
) -> LatencyFit:
    """Latency d (s) with ``ar(t + d) ~ cam(t)``; see the module docstring.

    ``cam_t`` (M,) / ``ar_t`` (N,) strictly increasing s; ``min_overlap``: share of camera
    samples that must fall inside the AR time range; ``accept_correlation``: below it the
    range keeps widening (up to ``max_abs``) in search of a better optimum. Raises LatencyError when no d in the
    (widened) range overlaps the two signals.
    """
    cam_t, cam_x = np.asarray(cam_t, np.float64), np.asarray(cam_x, np.float64)
    ar_t, ar_x = np.asarray(ar_t, np.float64), np.asarray(ar_x, np.float64)
    if np.any(np.diff(ar_t) <= 0):
        i = int(np.argmax(np.diff(ar_t) <= 0))
        raise LatencyError(f"AR pose times do not increase at sample {i + 1}")
    min_n = max(3, int(min_overlap * len(cam_t)))
    frame_dt = float(np.median(np.diff(cam_t))) if len(cam_t) > 1 else 1 / 30
    lo, hi = float(d_min), float(d_max)
    evals = 0
    # level 0: a grid no coarser than one video frame over [lo, hi], widened while the best
    # is at an edge, or is a poor match (a false optimum of a short sweep: look further out)
    while True:
        n = max(splits, math.ceil((hi - lo) / frame_dt)) + 1
        grid = np.linspace(lo, hi, n)
        costs = np.array([_cost(d, cam_t, cam_x, ar_t, ar_x, min_n)[0] for d in grid])
        evals += n
        k = int(np.argmin(costs))
        width = hi - lo
        can_widen = lo > -max_abs or hi < max_abs
        if not np.isfinite(costs[k]):
            if not can_widen:
                raise LatencyError(
                    f"no overlap in time: video [{cam_t[0]:.3f}, {cam_t[-1]:.3f}] s and poses "
                    f"[{ar_t[0]:.3f}, {ar_t[-1]:.3f}] s never overlap for latencies within "
                    f"+-{max_abs:g} s; check video_start and the clocks"
                )
            lo, hi = max(-max_abs, lo - width), min(max_abs, hi + width)
        elif k == 0 and lo > -max_abs:
            lo = max(-max_abs, lo - width / 2)
        elif k == n - 1 and hi < max_abs:
            hi = min(max_abs, hi + width / 2)
        elif 1.0 - costs[k] / 2.0 < accept_correlation and can_widen:
            lo, hi = max(-max_abs, lo - width / 2), min(max_abs, hi + width / 2)
        else:
            break
    coarse = {"latency_s": grid.tolist(), "mse": np.where(np.isfinite(costs), costs, -1).tolist()}
    search = (lo, hi)
    # finer levels: keep the best's neighbourhood, split it into `splits`
    while True:
        lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
        if hi - lo < tol:
            break
        grid = np.linspace(lo, hi, splits + 1)
        costs = np.array([_cost(d, cam_t, cam_x, ar_t, ar_x, min_n)[0] for d in grid])
        evals += len(grid)
        k = int(np.argmin(costs))
    d = float(grid[k])
    mse, sign, overlap = _cost(d, cam_t, cam_x, ar_t, ar_x, min_n)
    return LatencyFit(d, mse, 1.0 - mse / 2.0, sign, overlap, search, evals, coarse)


def calibrate_latency(
    video: str | os.PathLike,
    pose_time: np.ndarray,
    pose: np.ndarray,
    out: str | os.PathLike | None = None,
    axis: str = "x",
    video_start: float | None = None,
    marker_id: int | None = None,
    dictionary: str = "DICT_4X4_50",
    intrinsics: str | os.PathLike | None = None,
    marker_size: float = 0.06,
    d_min: float = -3.0,
    d_max: float = 3.0,
    min_detections: int = 30,
    min_correlation: float = 0.9,
    plot: bool = True,
    progress: bool = True,
) -> dict:
    """Track the marker, fit the latency, write ``out`` (latency.json) and a PNG beside it.

    ``pose_time`` (N,) board-clock s; ``pose`` (N, 7) xyz + xyzw. Returns the JSON dict.
    Raises LatencyError (after writing the JSON with ``verdict: failed`` when a fit exists)
    when the marker is seen too rarely, the motion is too small, the signals do not overlap
    in time or the best fit correlates below ``min_correlation``.
    """
    if axis not in AXES:
        raise LatencyError(f"axis must be one of {sorted(AXES)}, got {axis!r}")
    track = track_marker(
        video, video_start, marker_id, dictionary, intrinsics, marker_size, progress
    )
    ar_t = np.asarray(pose_time, np.float64)
    ar_x = np.asarray(pose, np.float64)[:, AXES[axis]]
    n = len(track.times)
    if n < max(min_detections, 0.1 * track.frames):
        raise LatencyError(
            f"{video}: marker {track.marker_id if track.marker_id is not None else '(any)'} "
            f"seen in only {n} of {track.frames} frames; no marker seen (wrong dictionary or "
            f"id, marker out of view or blurred?)"
        )
    motion_floor = 0.005 if track.units == "m" else 3.0
    if np.ptp(track.x) < 4 * motion_floor:
        raise LatencyError(
            f"{video}: the marker moved only {np.ptp(track.x):.3g} {track.units}: motion too "
            f"small; sweep the gripper side to side"
        )
    sel = (ar_t >= track.times[0] + d_min - 5) & (ar_t <= track.times[-1] + d_max + 5)
    if sel.sum() > 10 and np.ptp(ar_x[sel]) < 0.02:
        raise LatencyError(
            f"the AR pose moved only {np.ptp(ar_x[sel]) * 100:.1f} cm along {axis} around the "
            f"sweep: motion too small, or the wrong axis (axis=x|y|z)"
        )
    fit = estimate_latency(track.times, track.x, ar_t, ar_x, d_min, d_max)
    ok = fit.correlation >= min_correlation
    verdict = "good" if fit.correlation >= 0.97 else "fair" if ok else "failed"
    result = {
        "latency_s": fit.latency_s,
        "residual_mse": fit.mse,
        "correlation": fit.correlation,
        "sign": fit.sign,
        "verdict": verdict,
        "detections": n,
        "frames": track.frames,
        "marker_id": track.marker_id,
        "units": track.units,
        "fps": track.fps,
        "axis": axis,
        "video": str(video),
        "video_start": track.video_start,
        "video_start_source": track.video_start_source,
        "search_range_s": list(fit.search_range),
        "evaluations": fit.evaluations,
        "overlap_samples": fit.overlap,
        "convention": "board time = camera time + latency_s",
    }
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        # the signals the fit saw (the AR axis near the sweep only), so the fit can be drawn
        # again later (notebooks/02_session_qa.ipynb) without re-tracking the video
        lo, hi = fit.search_range
        near = (ar_t >= track.times[0] + lo - 5) & (ar_t <= track.times[-1] + hi + 5)
        trace = out.with_name(out.stem + "_trace.npz")
        np.savez(
            trace, cam_t=track.times, cam_x=track.x, ar_t=ar_t[near], ar_x=ar_x[near],
            grid=np.asarray(fit.coarse["latency_s"]), cost=np.asarray(fit.coarse["mse"]),
        )  # fmt: skip
        result["trace"] = str(trace)
        if plot:
            png = out.with_suffix(".png")
            viz.save_figure(latency_figure(result), png)
            result["plot"] = str(png)
        out.write_text(json.dumps(result, indent=2))
    if not ok:
        raise LatencyError(
            f"{video}: best fit is poor (correlation {fit.correlation:.3f} < {min_correlation} "
            f"at {fit.latency_s * 1e3:.1f} ms): the sweep and the AR track do not match; "
            f"check the axis, that the AR app was tracking, and the plot"
        )
    return result


def latency_figure(result: dict, folder: str | os.PathLike | None = None):
    """The fit of a ``latency.json`` (its dict, with the ``trace`` file
    :func:`calibrate_latency` writes beside it) as :func:`exumi_jax.viz.latency_figure`: the
    marker track against the AR axis before and after the shift, and the cost curve.
    ``folder``: where the JSON lies now (the trace is looked for there too, for a moved
    session). Raises ``FileNotFoundError`` naming the trace when it is missing (a calibration
    by an older version: run it again to get one)."""
    name = result.get("trace", "")
    candidates = [Path(name)] + ([Path(folder) / Path(name).name] if folder and name else [])
    path = next((p for p in candidates if name and p.is_file()), None)
    if path is None:
        raise FileNotFoundError(
            f"no fit trace {name!r} beside the latency result of {result.get('video')}: "
            "calibrations before this version did not write one; run the calibration again"
        )
    t = np.load(path)
    coarse = {"latency_s": t["grid"], "mse": t["cost"]}
    return viz.latency_figure(
        t["cam_t"], t["cam_x"], t["ar_t"], t["ar_x"], result["latency_s"], result["sign"], coarse
    )
