"""Session recorder: pose stream, gripper encoder and both tactile cameras, streamed to disk.

Each source runs in its own thread and writes its own chunked stream (``hw/streams.py``), so
memory stays bounded by one chunk per stream and a stream that dies (exception, unplugged
camera) is recorded as a fault in ``session.json`` while the others go on. ``session.json`` is
rewritten atomically every status period and at stop, so even a crash leaves counters that
are at most one period old. Ctrl-C (KeyboardInterrupt) stops every thread and closes every
file. Layout: docs/design.md, "Raw session layout".
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from exumi_jax import __version__
from exumi_jax.hw.as5600 import AS5600
from exumi_jax.hw.quest import DEFAULT_PORT, PoseReceiver
from exumi_jax.hw.streams import NpzChunkWriter, StreamCounters, VideoChunkWriter
from exumi_jax.hw.tactile_camera import CameraConfig, TactileCamera

__all__ = ["RecorderConfig", "Recorder", "SESSION_FORMAT"]

log = logging.getLogger(__name__)
SESSION_FORMAT = "exumi-raw-session/1"


@dataclass
class RecorderConfig:
    """Device configuration, written into ``session.json``. Paths of calibrations are copied
    into ``<out>/calibration/``. ``i2c_bus=None`` / camera ``None`` disables that stream."""

    out: str
    udp_port: int = DEFAULT_PORT
    i2c_bus: int | None = 2
    gripper_hz: float = 60.0
    left: str | None = "/dev/video0"
    right: str | None = "/dev/video2"
    camera_width: int = 640
    camera_height: int = 480
    camera_fps: float = 30.0
    camera_fourcc: str = "MJPG"
    # how camera chunks are stored: mp4v (~0.03 MB/s per camera, ~2.2 grey levels mean abs
    # error on real 9DTact frames) or FFV1 (lossless, ~5.4 MB/s per camera at 640 x 480 x 30);
    # benchmarks/recorder.py --video-codec measures both
    video_codec: str = "mp4v"
    chunk_s: float = 5.0
    status_every_s: float = 1.0
    gripper_calibration: str | None = None
    tactile_calibration_left: str | None = None
    tactile_calibration_right: str | None = None
    controller_calibration: str | None = None
    extra: dict = field(default_factory=dict)

    def camera(self, source: str) -> CameraConfig:
        return CameraConfig(
            source, self.camera_width, self.camera_height, self.camera_fps, self.camera_fourcc
        )


def _write_json_atomic(path: Path, doc: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(doc, indent=2, default=str))
    os.replace(tmp, path)


class Recorder:
    """Records one session into ``cfg.out``. Sources can be injected (tests, replays):
    ``pose`` a PoseReceiver (its sink is set here), ``encoder`` an AS5600, ``cameras`` a dict
    ``{"tactile_left": TactileCamera, ...}``. Missing ones are opened from ``cfg``."""

    def __init__(
        self,
        cfg: RecorderConfig,
        pose: PoseReceiver | None = None,
        encoder: AS5600 | None = None,
        cameras: dict[str, TactileCamera] | None = None,
        clock: Callable[[], float] = time.time,
    ):
        self.cfg, self.clock = cfg, clock
        self.root = Path(cfg.out)
        if (self.root / "session.json").exists():
            raise FileExistsError(f"{self.root}: already holds a session; choose a new --out")
        self.pose = pose if pose is not None else PoseReceiver(cfg.udp_port, clock=clock)
        self.encoder = encoder
        if self.encoder is None and cfg.i2c_bus is not None:
            self.encoder = AS5600.open(cfg.i2c_bus)
        if cameras is None:
            cameras = {}
            for name, src in (("tactile_left", cfg.left), ("tactile_right", cfg.right)):
                if src is not None:
                    cameras[name] = TactileCamera(cfg.camera(src), name, clock)
        self.cameras = cameras
        self.counters: dict[str, StreamCounters] = {"pose": self.pose.counters}
        if self.encoder is not None:
            self.counters["gripper"] = StreamCounters("gripper")
        for name, cam in self.cameras.items():
            self.counters[name] = cam.counters
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._writers: dict[str, Any] = {}
        self._rates: dict[str, float] = {}
        self._last = (0.0, {k: 0 for k in self.counters})
        self.start_time: float | None = None
        self.stop_time: float | None = None
        self.notes: list[str] = []
        self._calibration: dict[str, str | None] = {}

    # -- layout ------------------------------------------------------------------------
    def _copy_calibrations(self) -> dict[str, str | None]:
        cal = self.root / "calibration"
        cal.mkdir(parents=True, exist_ok=True)
        wanted = {
            "gripper.json": self.cfg.gripper_calibration,
            "tactile_left": self.cfg.tactile_calibration_left,
            "tactile_right": self.cfg.tactile_calibration_right,
            "controller.json": self.cfg.controller_calibration,
        }
        copied: dict[str, str | None] = {}
        for name, src in wanted.items():
            if src is None:
                self.notes.append(f"no {name} calibration given at record time")
                copied[name] = None
                continue
            s, d = Path(src), cal / name
            if not s.exists():
                raise FileNotFoundError(f"calibration {s} does not exist")
            shutil.copytree(s, d) if s.is_dir() else shutil.copy2(s, d)
            copied[name] = str(d.relative_to(self.root))
        return copied

    def session_doc(self, status: str) -> dict:
        faults = [f for c in self.counters.values() for f in c.faults]
        streams = {
            k: {**c.to_dict(), "rate_hz": round(self._rates.get(k, 0.0), 2)}
            for k, c in self.counters.items()
        }
        if self.encoder is not None:
            streams["gripper"]["read_errors"] = self.encoder.errors
            streams["gripper"]["failed_reads"] = self.encoder.failures
        return {
            "format": SESSION_FORMAT,
            "recorder_version": __version__,
            "status": status,
            "device": asdict(self.cfg),
            "start_time": self.start_time,
            "stop_time": self.stop_time,
            "streams": streams,
            "faults": faults,
            "calibration": self._calibration,
            "notes": self.notes,
        }

    # -- stream threads ----------------------------------------------------------------
    def _guard(self, name: str, body: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            try:
                body()
            except Exception as err:  # noqa: BLE001 - one dead stream must not stop the others
                self.counters[name].fault(f"{type(err).__name__}: {err}")
            finally:
                w = self._writers.get(name)
                if w is not None:
                    try:
                        w.close()
                    except Exception as err:  # noqa: BLE001
                        self.counters[name].fault(f"closing the stream failed: {err}")

        return run

    def _gripper_loop(self) -> None:
        assert self.encoder is not None
        c, w = self.counters["gripper"], self._writers["gripper"]
        period = 1.0 / self.cfg.gripper_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            c.received += 1
            raw = self.encoder.read_raw()
            t = self.clock()
            if raw is None:
                c.count("failed_read", "AS5600 read failed after retries")
            else:
                w.append(time=t, raw=raw)
                c.written += 1
            nxt += period
            self._stop.wait(max(0.0, nxt - time.monotonic()))

    def _camera_loop(self, name: str) -> None:
        cam, c, w = self.cameras[name], self.counters[name], self._writers[name]
        try:
            while not self._stop.is_set():
                r = cam.read()
                if r is None:
                    self.notes.append(f"{name}: source ended")
                    return
                w.append(r[1], r[0])
                c.written += 1
        finally:
            cam.release()

    def start(self) -> Recorder:
        streams = self.root / "streams"
        for sub in ("latency_calibration", "videos"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        self._calibration = self._copy_calibrations()
        cs = self.cfg.chunk_s
        pose_w = NpzChunkWriter(
            streams / "pose",
            {"time": np.float64, "pose": np.float64, "recording": np.bool_},
            cs,
        )
        self._writers["pose"] = pose_w
        self.pose.sink = lambda t, pose, rec: pose_w.append(time=t, pose=pose, recording=rec)
        if self.encoder is not None:
            self._writers["gripper"] = NpzChunkWriter(
                streams / "gripper", {"time": np.float64, "raw": np.uint16}, cs
            )
            self._threads.append(
                threading.Thread(target=self._guard("gripper", self._gripper_loop), daemon=True)
            )
        for name, cam in self.cameras.items():
            self._writers[name] = VideoChunkWriter(
                streams / name, cam.cfg.fps, cs, self.cfg.video_codec
            )
            body = self._guard(name, lambda n=name: self._camera_loop(n))
            self._threads.append(threading.Thread(target=body, name=name, daemon=True))
        self.start_time = self.clock()
        _write_json_atomic(self.root / "session.json", self.session_doc("recording"))
        self.pose.start()
        for th in self._threads:
            th.start()
        self._last = (time.monotonic(), {k: c.written for k, c in self.counters.items()})
        return self

    # -- status ------------------------------------------------------------------------
    def update_status(self) -> str:
        now, written = time.monotonic(), {k: c.written for k, c in self.counters.items()}
        t0, before = self._last
        if now > t0:
            self._rates = {k: (written[k] - before[k]) / (now - t0) for k in written}
        self._last = (now, written)
        _write_json_atomic(self.root / "session.json", self.session_doc("recording"))
        return self.status_line()

    def status_line(self) -> str:
        parts = [f"REC {'Y' if self.pose.recording else 'N'}"]
        for k, c in self.counters.items():
            s = f"{k} {self._rates.get(k, 0.0):5.1f}/s drop {c.dropped}"
            if c.gaps:
                s += f" gaps {c.gaps}"
            parts.append(s + (" DEAD" if c.dead else ""))
        return " | ".join(parts)

    def stop(self) -> dict:
        self._stop.set()
        self.pose.stop()
        for th in self._threads:
            th.join(timeout=5.0)
            if th.is_alive():
                self.notes.append(f"thread {th.name} did not stop within 5 s")
        self._writers["pose"].close()
        self.stop_time = self.clock()
        doc = self.session_doc("stopped")
        _write_json_atomic(self.root / "session.json", doc)
        return doc

    def run(self, duration_s: float | None = None, out=sys.stderr) -> dict:
        """Record until ``duration_s`` elapses or Ctrl-C; prints the status line meanwhile."""
        self.start()
        t_end = None if duration_s is None else time.monotonic() + duration_s
        tty = getattr(out, "isatty", lambda: False)()
        try:
            while t_end is None or time.monotonic() < t_end:
                wait = self.cfg.status_every_s
                if t_end is not None:
                    wait = min(wait, max(0.0, t_end - time.monotonic()))
                time.sleep(wait)
                line = self.update_status()
                print(("\r" + line) if tty else line, end="" if tty else "\n", file=out, flush=True)
        except KeyboardInterrupt:
            print("\nstopping (Ctrl-C)...", file=out)
        finally:
            doc = self.stop()
        if tty:
            print(file=out)
        return doc
