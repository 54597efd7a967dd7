"""``python -m exumi_jax.hw.record --out DIR``: record a raw session (see ``hw/recorder.py``).

Example on the board::

    python -m exumi_jax.hw.record --out sessions/2026-12-13_cups \\
        --left /dev/video0 --right /dev/video2 --i2c-bus 2 \\
        --gripper-calibration calib/gripper.json --controller-calibration calib/controller.json \\
        --tactile-calibration-left calib/tactile_left --tactile-calibration-right calib/tactile_right
"""

from __future__ import annotations

import argparse
import logging
import sys

from exumi_jax.hw.recorder import Recorder, RecorderConfig


def _none(v: str) -> str | None:
    return None if v.lower() in ("", "none", "off") else v


def main(argv: list[str] | None = None) -> int:
    d = RecorderConfig(out="")
    ap = argparse.ArgumentParser(prog="python -m exumi_jax.hw.record")
    ap.add_argument("--out", required=True, help="new session folder")
    ap.add_argument("--udp-port", type=int, default=d.udp_port)
    ap.add_argument("--i2c-bus", type=_none, default=str(d.i2c_bus), help="bus number or 'none'")
    ap.add_argument("--gripper-hz", type=float, default=d.gripper_hz)
    ap.add_argument("--left", type=_none, default=d.left, help="device, video file or 'none'")
    ap.add_argument("--right", type=_none, default=d.right)
    ap.add_argument("--camera-fps", type=float, default=d.camera_fps)
    ap.add_argument("--video-codec", default=d.video_codec, help="mp4v (small) or FFV1 (lossless)")
    ap.add_argument("--chunk-s", type=float, default=d.chunk_s)
    ap.add_argument("--duration", type=float, default=None, help="seconds (default: Ctrl-C)")
    for k in ("gripper", "controller", "tactile-left", "tactile-right"):
        ap.add_argument(f"--{k}-calibration", default=None)
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = RecorderConfig(
        out=a.out,
        udp_port=a.udp_port,
        i2c_bus=None if a.i2c_bus is None else int(a.i2c_bus),
        gripper_hz=a.gripper_hz,
        left=a.left,
        right=a.right,
        camera_fps=a.camera_fps,
        chunk_s=a.chunk_s,
        video_codec=a.video_codec,
        gripper_calibration=a.gripper_calibration,
        controller_calibration=a.controller_calibration,
        tactile_calibration_left=a.tactile_left_calibration,
        tactile_calibration_right=a.tactile_right_calibration,
    )
    try:
        rec = Recorder(cfg)
        doc = rec.run(a.duration)
    except (RuntimeError, FileExistsError, FileNotFoundError, OSError) as err:
        print(f"record FAILED: {err}", file=sys.stderr)
        return 1
    for k, s in doc["streams"].items():
        print(f"{k:14s} written {s['written']:7d}  dropped {s['dropped']:5d}  gaps {s['gaps']}")
    for f in doc["faults"]:
        print(f"FAULT {f['stream']}: {f['message']}", file=sys.stderr)
    print(f"session written to {cfg.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
