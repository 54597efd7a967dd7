"""Synthetic generator throughput: frames per second (MuJoCo physics, both 9DTact pads and the
wrist camera) on this machine, one process, for each camera renderer.

Run: python benchmarks/generator.py [--resolution 224] [--seconds 6] [--camera scene mujoco]
"""

from __future__ import annotations

import argparse
import time

from exumi_jax.sim.synthetic import EpisodeRenderer, SyntheticConfig


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--resolution", type=int, default=224)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=6.0, help="episode length, s")
    ap.add_argument("--camera", nargs="+", default=["scene", "mujoco"])
    args = ap.parse_args()
    print(
        f"resolution {args.resolution} x {args.resolution} (tactile_combined and camera0_rgb), 1 process"
    )
    for camera in args.camera:
        for mode in ("play", "task"):
            cfg = SyntheticConfig(
                mode=mode, resolution=args.resolution, episode_seconds=args.seconds, camera=camera
            )
            renderer = EpisodeRenderer(cfg)
            frames, active, slip, t0 = 0, 0, 0, time.perf_counter()
            for i in range(args.episodes):
                ep = renderer.episode(i)
                frames += len(ep["timestamp"])
                active += int(ep["sim_active"].sum())
                slip += int(ep["sim_slip"].sum())
            dt = time.perf_counter() - t0
            print(
                f"camera={camera:6s} {mode:5s} {frames:6d} frames in {dt:6.1f} s: "
                f"{frames / dt:7.1f} frames/s ({frames / dt / cfg.fps:5.2f}x real time), "
                f"active {active / frames:.0%}, slip {slip / frames:.0%}"
            )


if __name__ == "__main__":
    main()
