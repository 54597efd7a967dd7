"""Latency calibration accuracy and time on synthetic 30 s ArUco sweeps.

For 30 and 60 fps, a few seeds each (pose noise 1 mm, 2 ms packet jitter, 5 % occluded frames,
latencies drawn in [-0.3, 0.3] s), prints the absolute latency error and the time to calibrate
(marker detection + fit). Run: python benchmarks/latency.py [--seeds 3] [--seconds 30]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from exumi_jax.data.raw.latency import calibrate_latency, estimate_latency, track_marker
from exumi_jax.sim.synthetic_sweep import ArucoSweepConfig, render_sweep


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=30.0)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    print(f"{args.seconds:.0f} s sweep at 640 x 360, pose noise 1 mm, 5 % occluded frames")
    for fps in (30.0, 60.0):
        errs, t_track, t_fit = [], [], []
        for seed in range(args.seeds):
            lat = float(np.random.default_rng(seed).uniform(-0.3, 0.3))
            cfg = ArucoSweepConfig(seconds=args.seconds, fps=fps, latency=lat, seed=seed)
            truth = render_sweep(tmp / "s.mp4", cfg)
            t0 = time.perf_counter()
            track = track_marker(tmp / "s.mp4", progress=False)
            t1 = time.perf_counter()
            estimate_latency(track.times, track.x, truth.pose_time, truth.pose[:, 0])
            t_fit.append(time.perf_counter() - t1)
            t_track.append(t1 - t0)
            res = calibrate_latency(tmp / "s.mp4", truth.pose_time, truth.pose, progress=False)
            errs.append(abs(res["latency_s"] - lat) * 1e3)
        print(
            f"  {fps:2.0f} fps: |error| mean {np.mean(errs):.3f} ms, max {np.max(errs):.3f} ms "
            f"over {args.seeds} seeds; detection {np.mean(t_track):.2f} s "
            f"({track.frames / np.mean(t_track):.0f} frames/s), fit {np.mean(t_fit):.2f} s"
        )


if __name__ == "__main__":
    main()
