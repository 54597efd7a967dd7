import json

import numpy as np
import pytest

from exumi_jax.hw.as5600 import AS5600, GripperCalibration, average_reading, run_calibration


class FakeBus:
    def __init__(self, readings, fail_every=0):
        self.readings = list(readings)
        self.fail_every = fail_every
        self.calls = 0

    def read_i2c_block_data(self, addr, reg, length):
        assert (addr, reg, length) == (0x36, 0x0C, 2)
        self.calls += 1
        if self.fail_every and self.calls % self.fail_every == 0:
            raise OSError("Remote I/O error")
        raw = self.readings.pop(0)
        return [0xF0 | (raw >> 8), raw & 0xFF]  # upper nibble is not part of the angle


def test_reads_12_bit_angle_including_zero_and_retries():
    enc = AS5600(FakeBus([0, 4095, 1234], fail_every=2))
    assert enc.read_raw() == 0  # zero is a valid reading
    assert enc.read_raw() == 4095  # after one retried I/O error
    assert enc.errors == 1 and enc.failures == 0


def test_failed_read_is_counted_not_raised():
    class Dead:
        def read_i2c_block_data(self, *a):
            raise OSError("no ack")

    enc = AS5600(Dead(), retries=2)
    assert enc.read_raw() is None and enc.failures == 1 and enc.errors == 3


def _wrapping_table():
    # 11 cm .. 1 cm; the reading passes through 4095 -> 0 inside the travel
    widths = np.arange(11, 0, -1) / 100.0
    raw = (3600 + 110 * np.arange(11)) % 4096
    return widths, raw


def test_calibration_unwraps_the_4095_to_0_crossing():
    widths, raw = _wrapping_table()
    cal = GripperCalibration.from_points(list(zip(widths, raw, strict=True)))
    np.testing.assert_allclose(cal.width(raw), widths, atol=1e-12)
    # midway between two table entries on either side of the wrap
    between = (raw[4] + 55) % 4096  # raw[4] = 4040, +55 = 4095; raw[5] = 54 (wrapped)
    assert cal.width(between) == pytest.approx(0.065, abs=1e-9)
    assert cal.width((raw[5] + 55) % 4096) == pytest.approx(0.055, abs=1e-9)


def test_out_of_range_is_clamped_and_flagged():
    widths, raw = _wrapping_table()
    cal = GripperCalibration.from_points(list(zip(widths, raw, strict=True)))
    w, out = cal.width_flagged(np.array([raw[0] - 300, raw[5], (raw[-1] + 300) % 4096]))
    assert out.tolist() == [True, False, True]
    assert w[0] == pytest.approx(0.11) and w[2] == pytest.approx(0.01)


def test_reference_json_layout_round_trip(tmp_path):
    widths, raw = _wrapping_table()
    path = tmp_path / "gripper.json"
    path.write_text(
        json.dumps(
            {
                "metadata": {"units": "cm"},
                "calibration": [[float(w), int(r)] for w, r in zip(widths, raw, strict=True)],
            }
        )
    )
    cal = GripperCalibration.from_json(path)
    assert isinstance(cal.width(int(raw[3])), float)
    assert cal.width(int(raw[3])) == pytest.approx(widths[3])
    cal.to_json(tmp_path / "out.json")
    again = GripperCalibration.from_json(tmp_path / "out.json")
    np.testing.assert_allclose(again.width(raw), widths, atol=1e-12)
    # a table really written in centimetres is converted
    (tmp_path / "cm.json").write_text(
        json.dumps({"calibration": [[w * 100, int(r)] for w, r in zip(widths, raw, strict=True)]})
    )
    assert GripperCalibration.from_json(tmp_path / "cm.json").width(int(raw[0])) == pytest.approx(
        0.11
    )
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="bad.json"):
        GripperCalibration.from_json(tmp_path / "bad.json")


class GripperBus:
    """A fake bus whose reading follows the width the user was asked to set (wraps at 4095)."""

    def __init__(self, raw_at_11cm=3700, counts_per_cm=95.0, noise=2.0):
        self.raw0, self.k, self.noise = raw_at_11cm, counts_per_cm, noise
        self.width_cm = 11.0
        self.rng = np.random.default_rng(0)

    def prompt(self, text):
        self.width_cm = float(text.split(" to ")[1].split(" cm")[0])

    def read_i2c_block_data(self, addr, reg, length):
        raw = self.raw0 + self.k * (11.0 - self.width_cm) + self.rng.normal(0, self.noise)
        raw = int(round(raw)) % 4096
        return [raw >> 8, raw & 0xFF]


def test_average_reading_is_wrap_safe():
    class Wrap:
        i = 0

        def read_i2c_block_data(self, *a):
            Wrap.i += 1
            raw = (4094, 4095, 0, 1)[Wrap.i % 4]
            return [raw >> 8, raw & 0xFF]

    mean, spread, failed = average_reading(AS5600(Wrap()), samples=40, interval_s=0)
    assert min(mean, 4096 - mean) < 1.0 and spread < 2.0 and failed == 0


def test_interactive_calibration_across_the_wrap(tmp_path):
    bus = GripperBus()  # 11 cm -> 3700, 1 cm -> 3700 + 950 = 4650 -> 554 after the wrap
    calib = run_calibration(AS5600(bus), samples=15, prompt=bus.prompt, interval_s=0)
    calib.to_json(tmp_path / "g.json")
    back = GripperCalibration.from_json(tmp_path / "g.json")
    doc = json.loads((tmp_path / "g.json").read_text())
    assert len(doc["calibration"]) == 11 and doc["metadata"]["units"] == "m"
    # 6 cm sits at 3700 + 475 = 4175 -> 79 on the wire
    assert back.width(79) == pytest.approx(0.06, abs=5e-4)
    assert back.width(np.array([3700, 554])) == pytest.approx([0.11, 0.01], abs=5e-4)


def test_moving_gripper_is_asked_again():
    bus = GripperBus(noise=60.0)
    asked = []

    def prompt(text):
        asked.append(text)
        bus.prompt(text)
        bus.noise = 60.0 if len(asked) == 1 else 1.0  # still on the first try, then steady

    calib = run_calibration(AS5600(bus), widths_cm=(11, 1), samples=15, prompt=prompt, interval_s=0)
    assert len(asked) == 3 and "11 cm" in asked[1]
    assert calib.width(3700) == pytest.approx(0.11, abs=5e-4)
