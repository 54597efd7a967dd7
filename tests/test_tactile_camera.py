import cv2
import numpy as np
import pytest

from exumi_jax.assets import SENSOR_LEFT
from exumi_jax.hw.tactile_camera import (
    CameraConfig,
    SensorCheckError,
    TactileCamera,
    check_sensors,
    main,
    press_score,
)

REF = cv2.imread(str(SENSOR_LEFT / "camera_calibration" / "ref.png"))
PRESS = cv2.imread(str(SENSOR_LEFT / "camera_calibration" / "sample.png"))


def _video(path, n=12, size=(34, 26)):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30, size)
    for i in range(n):
        w.write(np.full((size[1], size[0], 3), 20 * i, np.uint8))
    w.release()
    return str(path)


def test_file_camera_stamps_every_frame_and_ends(tmp_path):
    src = _video(tmp_path / "v.mp4")
    ticks = iter([0.0, 1 / 30, 2 / 30, 5 / 30] + [1.0 + i / 30 for i in range(20)])
    cam = TactileCamera(
        CameraConfig(src, realtime=False), "tactile_left", clock=lambda: next(ticks)
    )
    got = [cam.read() for _ in range(12)]
    assert cam.read() is None  # end of file, not an error
    times = [t for t, _ in got]
    assert np.all(np.diff(times) > 0) and got[3][1].shape == (26, 34, 3)
    # 2/30 -> 5/30 skipped two frames, then 5/30 -> 1.0 skipped ~24: gaps, no duplicates
    assert cam.counters.gaps == 2 + 24 and cam.counters.received == 12


def test_looping_replay_is_paced_in_real_time(tmp_path):
    import time

    cam = TactileCamera(CameraConfig(_video(tmp_path / "v.mp4", n=5), fps=60, loop=True), "t")
    t0 = time.monotonic()
    got = [cam.read() for _ in range(15)]
    assert time.monotonic() - t0 > 13 / 60  # paced, and past the 5-frame file's end
    assert all(g is not None for g in got)


def test_unopenable_and_dead_cameras_fail_with_the_source_named():
    with pytest.raises(RuntimeError, match="nope.mp4"):
        TactileCamera(CameraConfig("/tmp/nope.mp4"), "tactile_left")

    class Dead:
        def isOpened(self):
            return True

        def set(self, *a):
            return True

        def grab(self):
            return False

        def release(self):
            pass

    cam = TactileCamera(
        CameraConfig("/dev/video9", max_failures=4),
        "tactile_right",
        capture_factory=lambda s: Dead(),
    )
    with pytest.raises(RuntimeError, match="4 consecutive failed grabs from '/dev/video9'"):
        cam.read()
    assert cam.counters.drops["failed_grab"] == 4


def test_press_score_separates_a_real_press_from_noise_and_exposure():
    rng = np.random.default_rng(0)
    noisy = np.clip(REF + rng.normal(0, 3, REF.shape), 0, 255).astype(np.uint8)
    brighter = np.clip(REF.astype(int) + 12, 0, 255).astype(np.uint8)
    assert press_score(PRESS, REF) > 20
    assert press_score(noisy, REF) < 3 and press_score(brighter, REF) < 3


class FakeSensor:
    def __init__(self, name):
        self.name, self.pressed = name, False
        self.rng = np.random.default_rng(len(name))

    def read(self):
        base = PRESS if self.pressed else REF
        return 0.0, np.clip(base + self.rng.normal(0, 2, base.shape), 0, 255).astype(np.uint8)


def _prompter(left, right, swap=False, dead=None):
    def prompt(text):
        left.pressed = right.pressed = False
        target = {"LEFT": left, "RIGHT": right}
        for side in ("LEFT", "RIGHT"):
            if f"the {side} sensor" in text:
                other = "RIGHT" if side == "LEFT" else "LEFT"
                cam = target[other if swap else side]
                if cam is not dead:
                    cam.pressed = True

    return prompt


def test_sensor_check_passes_and_saves_references(tmp_path):
    left, right = FakeSensor("tactile_left"), FakeSensor("tactile_right")
    rep = check_sensors(left, right, tmp_path, prompt=_prompter(left, right), frames=3)
    assert rep["left"]["pressed"] > 20 and rep["left"]["other"] < 3
    ref = cv2.imread(str(tmp_path / "tactile_right" / "camera_calibration" / "ref.png"))
    assert ref.shape == REF.shape and np.abs(ref.astype(int) - REF).mean() < 2


def test_sensor_check_catches_swapped_cables_and_a_dead_sensor(tmp_path):
    left, right = FakeSensor("tactile_left"), FakeSensor("tactile_right")
    with pytest.raises(SensorCheckError, match="swapped"):
        check_sensors(left, right, prompt=_prompter(left, right, swap=True), frames=3)
    with pytest.raises(SensorCheckError, match="no press seen on the RIGHT"):
        check_sensors(left, right, prompt=_prompter(left, right, dead=right), frames=3)


def test_check_cli_fails_cleanly_on_a_missing_camera(capsys):
    assert main(["check", "--left", "/tmp/none0.mp4", "--right", "/tmp/none1.mp4"]) == 1
    assert "none0.mp4" in capsys.readouterr().err
