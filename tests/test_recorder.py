"""The recorder against fakes: I2C bus, a UDP client replaying a trace, video files as cameras."""

import io
import json
import socket
import threading
import time

import cv2
import numpy as np

from exumi_jax.hw.as5600 import AS5600, GripperCalibration
from exumi_jax.hw.quest import PoseReceiver
from exumi_jax.hw.record import main
from exumi_jax.hw.recorder import Recorder, RecorderConfig
from exumi_jax.hw.streams import iter_video_stream, read_npz_stream, read_video_times
from exumi_jax.hw.tactile_camera import CameraConfig, TactileCamera


class FakeBus:
    def __init__(self):
        self.n = 0

    def read_i2c_block_data(self, addr, reg, length):
        self.n += 1
        if self.n % 7 == 0:
            raise OSError("Remote I/O error")  # retried inside AS5600
        raw = (4000 + self.n) % 4096  # crosses the wrap during the run
        return [raw >> 8, raw & 0xFF]


class DiesAfter:
    """A capture that delivers a few frames, then stops answering (an unplugged camera)."""

    def __init__(self, n):
        self.n = n

    def isOpened(self):
        return True

    def set(self, *a):
        return True

    def grab(self):
        self.n -= 1
        time.sleep(0.005)
        return self.n >= 0

    def retrieve(self):
        return True, np.zeros((48, 64, 3), np.uint8)

    def release(self):
        pass


def _video(path, n=9):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30, (64, 48))
    for i in range(n):
        w.write(np.full((48, 64, 3), 20 * i, np.uint8))
    w.release()
    return str(path)


def _sender(port, stop):
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    i = 0
    while not stop.is_set():
        if i % 50 == 0:
            tx.sendto(b"WF,0,0,0,0,0,0,1", ("127.0.0.1", port))
        msg = f"EE,{'Y' if i > 20 else 'N'},{0.001 * i},1,0,0,0,0,1"
        tx.sendto((msg if i % 13 else "garbage!").encode(), ("127.0.0.1", port))
        i += 1
        time.sleep(0.01)
    tx.close()


def test_recorder_streams_everything_and_survives_a_dead_camera(tmp_path):
    calib = tmp_path / "gripper.json"
    GripperCalibration.from_points([(0.01, 3900), (0.11, 200)]).to_json(calib)
    cfg = RecorderConfig(
        out=str(tmp_path / "session"),
        chunk_s=0.5,
        gripper_hz=100,
        status_every_s=0.5,
        gripper_calibration=str(calib),
    )
    vid = _video(tmp_path / "v.mp4")
    cams = {
        "tactile_left": TactileCamera(CameraConfig(vid, loop=True), "tactile_left"),
        "tactile_right": TactileCamera(CameraConfig(vid, loop=True), "tactile_right"),
        "tactile_spare": TactileCamera(
            CameraConfig("/dev/video7", max_failures=3),
            "tactile_spare",
            capture_factory=lambda s: DiesAfter(10),
        ),
    }
    pose = PoseReceiver(port=0, host="127.0.0.1")
    rec = Recorder(cfg, pose=pose, encoder=AS5600(FakeBus()), cameras=cams)
    stop = threading.Event()
    out = io.StringIO()
    runner = threading.Thread(target=lambda: rec.run(2.5, out=out))
    runner.start()
    while not pose.alive:  # port chosen at start
        time.sleep(0.01)
    sender = threading.Thread(target=_sender, args=(pose.port, stop))
    sender.start()
    runner.join()
    stop.set()
    sender.join()

    root = tmp_path / "session"
    doc = json.loads((root / "session.json").read_text())
    assert doc["status"] == "stopped" and doc["stop_time"] > doc["start_time"]
    assert (root / "calibration" / "gripper.json").exists()
    s = doc["streams"]
    # the dead camera is a fault; every other stream kept going to the end
    assert [f["stream"] for f in doc["faults"]] == ["tactile_spare"]
    assert "3 consecutive failed grabs" in doc["faults"][0]["message"]
    assert s["tactile_spare"]["dead"] and s["tactile_spare"]["written"] == 10

    pose_s = read_npz_stream(root / "streams" / "pose")
    assert len(pose_s["time"]) == s["pose"]["written"] > 100
    assert pose_s["pose"].shape[1] == 7 and pose_s["recording"].any()
    assert s["pose"]["drops"]["malformed"] > 5
    grip = read_npz_stream(root / "streams" / "gripper")
    assert len(grip["time"]) == s["gripper"]["written"] > 150
    assert 0 in grip["raw"] or grip["raw"].min() < 100  # wrapped readings recorded as is
    times = {"pose": pose_s["time"], "gripper": grip["time"]}
    for name in ("tactile_left", "tactile_right", "tactile_spare"):
        chunks = read_video_times(root / "streams" / name)
        frames = list(iter_video_stream(root / "streams" / name))
        assert len(frames) == s[name]["written"] and len(chunks) >= 1
        times[name] = np.array([t for t, _ in frames])
    for name in ("tactile_left", "tactile_right"):  # live to the end: many frames, many chunks
        assert len(times[name]) > 50 and len(read_video_times(root / "streams" / name)) >= 4
    for name, t in times.items():  # monotonic, across chunk boundaries, no duplicated times
        assert np.all(np.diff(t) > 0), name
        assert doc["start_time"] <= t[0] and t[-1] <= doc["stop_time"], name
    assert "REC Y" in out.getvalue() and "tactile_spare" in out.getvalue()
    assert not list(root.rglob(".*"))  # no temporary files left behind


def test_record_cli_runs_and_refuses_to_overwrite(tmp_path, capsys):
    vid = _video(tmp_path / "v.mp4", n=12)
    args = ["--out", str(tmp_path / "s"), "--i2c-bus", "none", "--udp-port", "0"]
    args += ["--left", vid, "--right", vid, "--duration", "1", "--chunk-s", "0.2"]
    assert main(args) == 0
    doc = json.loads((tmp_path / "s" / "session.json").read_text())
    assert doc["streams"]["tactile_left"]["written"] == 12  # the file ended: noted, not a fault
    assert any("source ended" in n for n in doc["notes"]) and not doc["faults"]
    assert "gripper" not in doc["streams"]
    assert main(args) == 1
    assert "already holds a session" in capsys.readouterr().err


def test_ctrl_c_stops_every_stream_and_closes_files(tmp_path, monkeypatch):
    vid = _video(tmp_path / "v.mp4")
    cams = {"tactile_left": TactileCamera(CameraConfig(vid, loop=True), "tactile_left")}
    cfg = RecorderConfig(out=str(tmp_path / "s"), chunk_s=60.0, status_every_s=0.3)
    pose = PoseReceiver(port=0, host="127.0.0.1")
    rec = Recorder(cfg, pose=pose, encoder=AS5600(FakeBus()), cameras=cams)
    real = Recorder.update_status
    calls = {"n": 0}

    def update_status(self):  # the main thread's loop: Ctrl-C lands here
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(self)

    monkeypatch.setattr(Recorder, "update_status", update_status)
    out = io.StringIO()
    doc = rec.run(None, out=out)  # no duration: only Ctrl-C ends it
    assert "Ctrl-C" in out.getvalue() and doc["status"] == "stopped" and not doc["faults"]
    # chunks were still open (chunk_s=60): closing flushed them, nothing is lost
    root = tmp_path / "s" / "streams"
    grip = read_npz_stream(root / "gripper")["time"]
    assert len(grip) == doc["streams"]["gripper"]["written"] > 20
    frames = list(iter_video_stream(root / "tactile_left"))
    assert len(frames) == doc["streams"]["tactile_left"]["written"] > 10
    assert not pose.alive
