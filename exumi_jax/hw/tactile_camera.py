"""9DTact fingertip cameras: OpenCV capture with grab-time stamps, and the sensor check CLI.

A camera is a device path/index (MJPG 640 x 480 at 30 fps by default) or, for tests and
replays, a video file (optionally paced in real time). Every frame is stamped with the board
clock when it is grabbed. A frame the device skipped shows up as a longer interval: it is
counted as a gap (``counters.gaps``), never filled with a duplicated frame.

``python -m exumi_jax.hw.tactile_camera check --left /dev/video0 --right /dev/video2 --out DIR``
asks the user to press each sensor in turn and verifies the press is seen by the camera of
that side (catching swapped cables), then saves each sensor's no-contact reference frame as
``DIR/tactile_{left,right}/camera_calibration/ref.png`` (the 9DTact calibration layout).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from exumi_jax.hw.streams import StreamCounters

__all__ = ["CameraConfig", "TactileCamera", "press_score", "check_sensors", "SensorCheckError"]

log = logging.getLogger(__name__)


@dataclass
class CameraConfig:
    """``source``: ``/dev/videoN``, an index, or a video file. ``realtime`` paces file sources
    at ``fps`` (a replay behaves like a camera); ``loop`` restarts a file at its end."""

    source: str | int
    width: int = 640
    height: int = 480
    fps: float = 30.0
    fourcc: str = "MJPG"
    realtime: bool = True
    loop: bool = False
    max_failures: int = 30  # consecutive failed grabs before the stream is declared dead


def _is_file(source: str | int) -> bool:
    return isinstance(source, str) and Path(source).is_file() and not source.startswith("/dev/")


class TactileCamera:
    """One camera. ``read() -> (t, frame (H, W, 3) uint8 BGR)`` or None at the end of a file.

    Raises ``RuntimeError`` naming the source when it cannot be opened or after
    ``max_failures`` consecutive failed grabs.
    """

    def __init__(
        self,
        cfg: CameraConfig,
        name: str = "tactile",
        clock: Callable[[], float] = time.time,
        capture_factory: Callable[..., cv2.VideoCapture] = cv2.VideoCapture,
    ):
        self.cfg, self.name, self.clock = cfg, name, clock
        self.counters = StreamCounters(name)
        self.is_file = _is_file(cfg.source)
        src = cfg.source
        if isinstance(src, str) and src.isdigit():
            src = int(src)
        self.cap = capture_factory(src)
        if not self.cap.isOpened():
            raise RuntimeError(f"{name}: cannot open camera {cfg.source!r}")
        if not self.is_file:
            self.cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*cfg.fourcc))
            self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.width)
            self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.height)
            self.cap.set(cv2.CAP_PROP_FPS, cfg.fps)
        self._t_start: float | None = None
        self._n = 0
        self._last_t: float | None = None
        self._fail_run = 0

    def _pace(self) -> None:
        if not (self.is_file and self.cfg.realtime):
            return
        if self._t_start is None:
            self._t_start = self.clock()
        wait = self._t_start + self._n / self.cfg.fps - self.clock()
        if wait > 0:
            time.sleep(wait)

    def read(self) -> tuple[float, np.ndarray] | None:
        c = self.counters
        while True:
            self._pace()
            ok = self.cap.grab()
            t = self.clock()  # grab time: the closest the board gets to exposure time
            if ok:
                ok, frame = self.cap.retrieve()
            if ok:
                break
            if self.is_file:
                if not self.cfg.loop:
                    return None
                self.cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                continue
            self._fail_run += 1
            c.count("failed_grab", f"{self.cfg.source}: grab failed")
            if self._fail_run >= self.cfg.max_failures:
                raise RuntimeError(
                    f"{self.name}: {self._fail_run} consecutive failed grabs from "
                    f"{self.cfg.source!r} (unplugged?)"
                )
        self._fail_run = 0
        self._n += 1
        c.received += 1
        if self._last_t is not None:
            dt = t - self._last_t
            if dt <= 0:  # board clock stepped back: drop rather than break monotonic times
                c.count("clock_backwards", f"grab time {t:.6f} <= previous {self._last_t:.6f}")
                return self.read()
            missed = int(round(dt * self.cfg.fps)) - 1
            if missed > 0 and dt > 1.5 / self.cfg.fps:
                c.gaps += missed
        self._last_t = t
        return t, frame

    def release(self) -> None:
        self.cap.release()


# -- sensor check ------------------------------------------------------------------------


class SensorCheckError(RuntimeError):
    pass


def _grey(frame: np.ndarray) -> np.ndarray:
    g = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY).astype(np.float32)
    return cv2.GaussianBlur(g, (0, 0), 3)


def press_score(frame: np.ndarray, ref: np.ndarray) -> float:
    """How strongly ``frame`` differs from the no-contact ``ref`` (grey levels).

    The mean of the top 1 % absolute differences after blurring, with the median difference
    removed first so an exposure change of the whole image does not read as a press.
    Real 9DTact press vs its reference: ~27; sensor noise: ~1.
    """
    d = _grey(frame) - _grey(ref)
    d = np.abs(d - np.median(d)).ravel()
    k = max(1, d.size // 100)
    return float(np.mean(np.partition(d, d.size - k)[-k:]))


def _frames(cam: TactileCamera, n: int) -> list[np.ndarray]:
    out = []
    for _ in range(n):
        r = cam.read()
        if r is None:
            raise SensorCheckError(f"{cam.name}: the camera stopped delivering frames")
        out.append(r[1])
    return out


def check_sensors(
    left: TactileCamera,
    right: TactileCamera,
    out_dir: str | Path | None = None,
    prompt: Callable[[str], object] = input,
    frames: int = 10,
    min_score: float = 6.0,
    ratio: float = 2.0,
) -> dict:
    """Interactive check that each press is seen by the camera of its side.

    Returns ``{"left": {...}, "right": {...}}`` with the scores; raises ``SensorCheckError``
    saying what is wrong (no press seen, or the two cameras swapped). Saves the reference
    frames (median of ``frames`` no-contact frames) under ``out_dir`` when given.
    """
    prompt("Release both sensors (no contact), then press Enter: ")
    refs = {
        side: np.median(np.stack(_frames(cam, frames)), axis=0).astype(np.uint8)
        for side, cam in (("left", left), ("right", right))
    }
    report = {}
    cams = {"left": left, "right": right}
    for side, other in (("left", "right"), ("right", "left")):
        prompt(f"Press and hold the {side.upper()} sensor, then press Enter: ")
        scores = {s: max(press_score(f, refs[s]) for f in _frames(cams[s], frames)) for s in cams}
        report[side] = {"pressed": scores[side], "other": scores[other]}
        if scores[other] >= min_score and scores[other] > ratio * scores[side]:
            raise SensorCheckError(
                f"pressing the {side.upper()} sensor changed the {other.upper()} camera "
                f"({scores[other]:.1f} vs {scores[side]:.1f} grey levels): the cameras are "
                f"swapped; swap the cables or the --left/--right devices"
            )
        if scores[side] < min_score:
            raise SensorCheckError(
                f"no press seen on the {side.upper()} camera ({scores[side]:.1f} < {min_score} "
                f"grey levels); is the sensor lit and the gel in place?"
            )
        if scores[side] < ratio * scores[other]:
            raise SensorCheckError(
                f"pressing the {side.upper()} sensor changed both cameras alike "
                f"({scores[side]:.1f} vs {scores[other]:.1f}); press one sensor only"
            )
    if out_dir is not None:
        for side, ref in refs.items():
            d = Path(out_dir) / f"tactile_{side}" / "camera_calibration"
            d.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(d / "ref.png"), ref)
        report["saved"] = str(out_dir)
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m exumi_jax.hw.tactile_camera")
    sub = ap.add_subparsers(dest="cmd", required=True)
    ck = sub.add_parser("check", help="press each sensor; verify sides; save reference frames")
    ck.add_argument("--left", required=True, help="left sensor camera (device or video file)")
    ck.add_argument("--right", required=True, help="right sensor camera")
    ck.add_argument(
        "--out",
        default="calibration",
        help="calibration folder: tactile_{left,right}/camera_calibration/ref.png",
    )
    ck.add_argument("--frames", type=int, default=10)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        left = TactileCamera(CameraConfig(args.left), "tactile_left")
        right = TactileCamera(CameraConfig(args.right), "tactile_right")
        report = check_sensors(left, right, args.out, frames=args.frames)
    except (SensorCheckError, RuntimeError) as err:
        print(f"sensor check FAILED: {err}", file=sys.stderr)
        return 1
    for side in ("left", "right"):
        r = report[side]
        print(f"{side:5s}: press {r['pressed']:5.1f}  other side {r['other']:5.1f} grey levels")
    print(f"sensor check passed; reference frames saved under {report['saved']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
