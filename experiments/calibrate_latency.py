"""AR-to-camera latency from an ArUco sweep video.

    python -m experiments.calibrate_latency video=SWEEP.mp4 poses=POSES.npz out=latency.json \\
        [video_start=UNIX_SECONDS] [intrinsics=gopro.json] [marker_id=4] [marker_size=0.06] [axis=x]

``POSES.npz`` holds ``time`` (N,) float64 board-clock s and ``pose`` (N, 7) xyz + xyzw.
The video's start defaults to its GoPro timecode (to the frame), else its MP4 creation time
(UTC, 1 s); ``video_start=`` wins over both.
Writes ``latency.json`` (``latency_s``: board time = camera time + latency_s) and a PNG of
both curves before and after alignment. Exits 1 with a one-line reason when the fit fails.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from exumi_jax.cli import hydra_entry_point
from exumi_jax.data.raw.latency import AXES, LatencyError, calibrate_latency


@dataclass
class CalibrateLatencyConfig:
    video: str = "???"
    poses: str = "???"
    out: str = "latency.json"
    video_start: float | None = None  # unix s; default: the timecode, else the creation time
    intrinsics: str | None = None  # GoPro fisheye JSON; without it the fit uses pixels
    marker_id: int | None = None  # default: the id seen most often
    marker_size: float = 0.06  # m, printed side length (used with intrinsics)
    dictionary: str = "DICT_4X4_50"
    axis: str = "x"  # AR axis of the sweep
    d_min: float = -3.0  # initial search range (s); widened automatically at an edge
    d_max: float = 3.0
    min_correlation: float = 0.9
    plot: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        if self.axis not in AXES:
            raise ValueError(f"axis must be one of {sorted(AXES)}, got {self.axis!r}")
        if not self.d_min < self.d_max:
            raise ValueError(f"d_min ({self.d_min}) must be below d_max ({self.d_max})")


def load_poses(path: str) -> tuple[np.ndarray, np.ndarray]:
    p = Path(path)
    try:
        with np.load(p) as z:
            t, pose = np.asarray(z["time"], np.float64), np.asarray(z["pose"], np.float64)
    except (OSError, KeyError, ValueError) as err:
        raise LatencyError(f"{p}: not a POSES.npz with 'time' and 'pose' ({err})") from err
    if pose.ndim != 2 or pose.shape[1] != 7 or len(t) != len(pose):
        raise LatencyError(f"{p}: pose must be (N, 7) with N = len(time), got {pose.shape}")
    return t, pose


def run(cfg: CalibrateLatencyConfig) -> dict:
    if not Path(cfg.video).is_file():
        raise LatencyError(f"{cfg.video}: no such video")
    t, pose = load_poses(cfg.poses)
    res = calibrate_latency(
        cfg.video, t, pose, cfg.out, cfg.axis, cfg.video_start, cfg.marker_id, cfg.dictionary,
        cfg.intrinsics, cfg.marker_size, cfg.d_min, cfg.d_max,
        min_correlation=cfg.min_correlation, plot=cfg.plot, progress=cfg.progress,
    )  # fmt: skip
    print(f"latency {res['latency_s'] * 1e3:.2f} ms  ({res['verdict']})")
    print(f"  correlation {res['correlation']:.4f}, residual MSE {res['residual_mse']:.4f}")
    print(f"  marker {res['marker_id']} seen in {res['detections']} / {res['frames']} frames")
    print(f"  video start {res['video_start']:.3f} ({res['video_start_source']})")
    print(f"  wrote {cfg.out}" + (f" and {res['plot']}" if "plot" in res else ""))
    return res


main = hydra_entry_point("calibrate_latency", CalibrateLatencyConfig, run)

if __name__ == "__main__":
    main()
