"""Recorder throughput and memory over a long run, against replayed sources.

Two 640 x 480 tactile cameras (a real 9DTact frame pair, looped from memory so the recorder
gets the frames unaltered and decoding costs nothing, paced at 30 fps), the pose stream at ~100 Hz over
UDP and the encoder at 100 Hz (fake bus). Prints per-stream rates, RSS over time (must stay
flat: nothing accumulates), disk use per camera and for the session, and the round-trip error
of the tactile frames in grey levels for the chosen camera codec. The replay repeats two still
frames, so mp4v (inter-frame) sizes are a lower bound: a live camera's frame-to-frame noise
costs mp4v more; FFV1 (intra-only, lossless) is near its live size.
Run: python benchmarks/recorder.py [--seconds 20] [--video-codec mp4v|FFV1]
"""

from __future__ import annotations

import argparse
import io
import shutil
import socket
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from exumi_jax.assets import SENSOR_LEFT
from exumi_jax.hw.as5600 import AS5600
from exumi_jax.hw.quest import PoseReceiver
from exumi_jax.hw.recorder import Recorder, RecorderConfig
from exumi_jax.hw.streams import iter_video_stream
from exumi_jax.hw.tactile_camera import CameraConfig, TactileCamera


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1024
    return float("nan")


class MemoryReplay:
    """A capture that loops frames held in memory (no decoder: the CPU goes to the recorder)."""

    def __init__(self, frames: list[np.ndarray]):
        self.frames, self.i = frames, -1

    def isOpened(self) -> bool:
        return True

    def set(self, *a) -> bool:
        return True

    def grab(self) -> bool:
        self.i = (self.i + 1) % len(self.frames)
        return True

    def retrieve(self) -> tuple[bool, np.ndarray]:
        return True, self.frames[self.i]

    def release(self) -> None:
        pass


class Bus:
    n = 0

    def read_i2c_block_data(self, *a):
        Bus.n += 1
        raw = Bus.n % 4096
        return [raw >> 8, raw & 0xFF]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--video-codec", default="mp4v", choices=["mp4v", "FFV1"])
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    ref = cv2.imread(str(SENSOR_LEFT / "camera_calibration" / "ref.png"))
    press = cv2.imread(str(SENSOR_LEFT / "camera_calibration" / "sample.png"))
    replay = [press if (i // 15) % 2 else ref for i in range(60)]
    src = str(SENSOR_LEFT / "camera_calibration" / "ref.png")  # a file source: paced at 30 fps
    cams = {
        n: TactileCamera(
            CameraConfig(src, loop=True), n, capture_factory=lambda _: MemoryReplay(replay)
        )
        for n in ("tactile_left", "tactile_right")
    }
    pose = PoseReceiver(port=0, host="127.0.0.1")
    cfg = RecorderConfig(
        out=str(tmp / "session"),
        gripper_hz=100,
        status_every_s=1.0,
        video_codec=args.video_codec,
    )
    rec = Recorder(cfg, pose=pose, encoder=AS5600(Bus()), cameras=cams)
    stop = threading.Event()
    samples: list[tuple[float, float]] = []

    def send() -> None:
        while not pose.alive:
            time.sleep(0.01)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.sendto(b"WF,0,0,0,0,0,0,1", ("127.0.0.1", pose.port))
        i = 0
        while not stop.is_set():
            tx.sendto(f"EE,Y,{i * 1e-4},1,0,0,0,0,1".encode(), ("127.0.0.1", pose.port))
            i += 1
            time.sleep(0.01)

    def watch() -> None:
        t0 = time.monotonic()
        while not stop.is_set():
            samples.append((time.monotonic() - t0, rss_mb()))
            time.sleep(1.0)

    threads = [threading.Thread(target=send), threading.Thread(target=watch)]
    for th in threads:
        th.start()
    t0 = time.process_time()
    doc = rec.run(args.seconds, out=io.StringIO())
    cpu = time.process_time() - t0
    stop.set()
    for th in threads:
        th.join()

    codec = args.video_codec
    print(
        f"recorded {args.seconds:.0f} s with {codec}, "
        f"CPU {cpu / args.seconds * 100:.0f} % of one core"
    )
    for k, s in doc["streams"].items():
        rate = s["written"] / args.seconds
        print(f"  {k:14s} {s['written']:6d} written  {rate:6.1f}/s  dropped {s['dropped']}")
    n = len(samples)
    picks = [samples[i] for i in sorted({1, n // 2, n - 1}) if 0 <= i < n]
    print("  RSS MB over time: " + ", ".join(f"{t:.0f}s {m:.0f}" for t, m in picks))

    def disk_mb(d: Path) -> float:
        return sum(p.stat().st_size for p in d.rglob("*") if p.is_file()) / 1e6

    for name in cams:
        mb, n_frames = disk_mb(tmp / "session" / "streams" / name), doc["streams"][name]["written"]
        print(
            f"  {name} on disk ({codec}) {mb:.1f} MB: {mb / args.seconds:.2f} MB/s per camera, "
            f"{mb * 1e3 / max(n_frames, 1):.1f} kB/frame"
        )
    disk = disk_mb(tmp / "session")
    print(f"  session on disk {disk:.1f} MB ({disk / args.seconds:.2f} MB/s)")
    # round trip of the real frames: what the chunked video costs the tactile signal
    frames = [f for _, f in iter_video_stream(tmp / "session" / "streams" / "tactile_left")]
    err = []
    for f in frames[:300]:
        a = f.astype(np.float32)
        err.append(min(np.abs(a - ref).mean(), np.abs(a - press).mean()))
    print(f"  {codec} round trip mean abs error {np.mean(err):.2f} grey levels")
    shutil.rmtree(tmp)  # FFV1 sessions take ~11 MB/s


if __name__ == "__main__":
    main()
