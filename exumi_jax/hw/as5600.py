"""AS5600 magnetic encoder (gripper width) and its calibration to metres.

The AS5600 sits on I2C (address 0x36); its 12-bit RAW ANGLE is registers 0x0C (high nibble) and
0x0D (low byte). The bus is injected (``smbus2.SMBus`` on the board, a fake in tests). A reading
of 0 is a valid angle; I/O errors are retried, counted and logged, never fatal.

``python -m exumi_jax.hw.as5600 calibrate --bus 2 --out gripper.json`` walks the user through
widths 11 cm .. 1 cm and writes the table (widths in metres).

The gripper's travel can cross the 4095 -> 0 wrap of the 12-bit reading, so the calibration
unwraps its table and every query: ``width(raw)`` maps a reading (or an array of readings) to
metres; readings outside the calibrated range are clamped to it and flagged.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

__all__ = [
    "AS5600",
    "GripperCalibration",
    "I2CBus",
    "ADDRESS",
    "RAW_ANGLE_REG",
    "FULL_TURN",
    "average_reading",
    "run_calibration",
]

log = logging.getLogger(__name__)
ADDRESS = 0x36
RAW_ANGLE_REG = 0x0C
FULL_TURN = 4096


class I2CBus(Protocol):
    def read_i2c_block_data(self, addr: int, reg: int, length: int) -> list[int]: ...


@dataclass
class AS5600:
    """Reads the raw 12-bit angle. ``failures`` counts reads that failed after all retries."""

    bus: I2CBus
    address: int = ADDRESS
    retries: int = 3
    failures: int = 0
    errors: int = 0
    last_error: str = ""

    @classmethod
    def open(cls, bus_number: int, **kw: Any) -> AS5600:
        from smbus2 import SMBus

        return cls(SMBus(bus_number), **kw)

    def read_raw(self) -> int | None:
        """The raw angle 0..4095, or None when every retry failed (counted and logged)."""
        for _ in range(self.retries + 1):
            try:
                hi, lo = self.bus.read_i2c_block_data(self.address, RAW_ANGLE_REG, 2)
                return ((hi & 0x0F) << 8) | (lo & 0xFF)
            except OSError as err:
                self.errors += 1
                self.last_error = str(err)
        self.failures += 1
        log.warning(
            "AS5600 at 0x%02x: read failed after %d tries (%s)",
            self.address,
            self.retries + 1,
            self.last_error,
        )
        return None


def _unwrap(raw: np.ndarray) -> np.ndarray:
    """Unwrap a sequence of 12-bit readings so consecutive steps lie in [-2048, 2048)."""
    raw = np.asarray(raw, np.float64)
    steps = (np.diff(raw) + FULL_TURN / 2) % FULL_TURN - FULL_TURN / 2
    return np.concatenate([[raw[0]], raw[0] + np.cumsum(steps)])


@dataclass
class GripperCalibration:
    """Piecewise-linear map from raw readings to width (m), built from ``(width_m, raw)`` points.

    Attributes:
      widths: ``(K,)`` m, ascending. raw: ``(K,)`` unwrapped readings (monotonic).
    """

    widths: np.ndarray
    raw: np.ndarray
    metadata: dict = field(default_factory=dict)

    @classmethod
    def from_points(
        cls, points: list[tuple[float, float]], metadata: dict | None = None
    ) -> GripperCalibration:
        pts = sorted((float(w), float(r)) for w, r in points)
        if len(pts) < 2:
            raise ValueError("a gripper calibration needs at least 2 (width, raw) points")
        widths = np.array([p[0] for p in pts])
        raw = _unwrap(np.array([p[1] for p in pts]))
        d = np.diff(raw)
        if not (np.all(d > 0) or np.all(d < 0)):
            raise ValueError(
                f"raw readings are not monotonic in width after unwrapping: {raw.tolist()}"
            )
        return cls(widths, raw, dict(metadata or {}))

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> GripperCalibration:
        """Read ``{"metadata": {...}, "calibration": [[width_m, raw], ...]}`` (the reference layout).

        The reference tool labels the widths "cm" but writes metres; values above 0.5 are taken
        as centimetres and converted (a gripper is not half a metre wide), with a log line.
        """
        p = Path(path)
        try:
            doc = json.loads(p.read_text())
            points = [(float(w), float(r)) for w, r in doc["calibration"]]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise ValueError(f"{p}: not a gripper calibration ({err})") from err
        if max(w for w, _ in points) > 0.5:
            log.warning("%s: widths look like centimetres; converting to metres", p)
            points = [(w / 100.0, r) for w, r in points]
        return cls.from_points(points, doc.get("metadata", {}))

    def to_json(self, path: str | os.PathLike) -> None:
        raw = np.mod(self.raw, FULL_TURN)
        doc = {
            "metadata": {**self.metadata, "units": "m"},
            "calibration": [
                [float(w), int(round(r))] for w, r in zip(self.widths, raw, strict=True)
            ],
        }
        Path(path).write_text(json.dumps(doc, indent=2))

    def _unwrap_query(self, raw: np.ndarray) -> np.ndarray:
        centre = 0.5 * (self.raw.min() + self.raw.max())
        return raw + np.round((centre - raw) / FULL_TURN) * FULL_TURN

    def width_flagged(self, raw: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(width_m, out_of_range)`` for readings ``raw`` (scalar or array)."""
        r = self._unwrap_query(np.asarray(raw, np.float64))
        order = np.argsort(self.raw)
        xp, fp = self.raw[order], self.widths[order]
        out = (r < xp[0]) | (r > xp[-1])
        return np.interp(r, xp, fp), out

    def width(self, raw: Any) -> float | np.ndarray:
        """Width in metres; out-of-range readings are clamped (see :meth:`width_flagged`)."""
        w, out = self.width_flagged(raw)
        if np.any(out):
            log.debug(
                "%d gripper reading(s) outside the calibrated range were clamped", int(np.sum(out))
            )
        return float(w) if np.ndim(w) == 0 else w


# -- interactive calibration ---------------------------------------------------------------


def average_reading(
    sensor: AS5600, samples: int = 20, interval_s: float = 0.01
) -> tuple[float, float, int]:
    """``(mean, spread, failed)`` of ``samples`` readings: a circular mean (safe across the
    4095 -> 0 wrap) in raw counts, the circular standard deviation in counts, failed reads."""
    vals, failed = [], 0
    for _ in range(samples):
        r = sensor.read_raw()
        if r is None:
            failed += 1
        else:
            vals.append(r)
        if interval_s:
            time.sleep(interval_s)
    if not vals:
        raise RuntimeError(f"AS5600 at 0x{sensor.address:02x}: every read failed")
    ang = np.asarray(vals) * (2 * np.pi / FULL_TURN)
    c, s = np.mean(np.cos(ang)), np.mean(np.sin(ang))
    mean = (np.arctan2(s, c) % (2 * np.pi)) * FULL_TURN / (2 * np.pi)
    spread = np.sqrt(max(0.0, -2 * np.log(max(np.hypot(c, s), 1e-12)))) * FULL_TURN / (2 * np.pi)
    return float(mean), float(spread), failed


def run_calibration(
    sensor: AS5600,
    widths_cm: Sequence[float] = tuple(range(11, 0, -1)),
    samples: int = 20,
    prompt: Callable[[str], object] = input,
    interval_s: float = 0.01,
    max_spread: float = 8.0,
    metadata: dict | None = None,
) -> GripperCalibration:
    """Prompt for each width (cm), average ``samples`` readings, return the calibration.

    A width whose readings spread more than ``max_spread`` counts (the gripper moved) is asked
    again. Raises ValueError if the table is not monotonic (a width was skipped or mis-set).
    """
    points = []
    for w in widths_cm:
        while True:
            prompt(f"Set the gripper to {w:g} cm and hold it, then press Enter: ")
            mean, spread, failed = average_reading(sensor, samples, interval_s)
            if spread <= max_spread:
                break
            print(f"  readings spread {spread:.1f} counts (> {max_spread}): hold still, again")
        print(f"  {w:5.1f} cm -> raw {mean:7.1f} (spread {spread:.1f}, {failed} failed reads)")
        points.append((w / 100.0, mean))
    meta = {
        "device": "AS5600",
        "address": sensor.address,
        "samples_per_width": samples,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        **(metadata or {}),
    }
    return GripperCalibration.from_points(points, meta)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m exumi_jax.hw.as5600")
    sub = ap.add_subparsers(dest="cmd", required=True)
    cal = sub.add_parser("calibrate", help="interactive width calibration (11 cm .. 1 cm)")
    cal.add_argument("--bus", type=int, required=True, help="I2C bus number (e.g. 2)")
    cal.add_argument("--out", required=True, help="output JSON (widths in metres)")
    cal.add_argument("--samples", type=int, default=20, help="readings averaged per width")
    cal.add_argument("--address", type=lambda v: int(v, 0), default=ADDRESS)
    rd = sub.add_parser("read", help="print raw readings (and widths with --calib)")
    rd.add_argument("--bus", type=int, required=True)
    rd.add_argument("--calib", default=None)
    rd.add_argument("--count", type=int, default=20)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    sensor = AS5600.open(args.bus, **({"address": args.address} if args.cmd == "calibrate" else {}))
    if args.cmd == "read":
        calib = GripperCalibration.from_json(args.calib) if args.calib else None
        for _ in range(args.count):
            r = sensor.read_raw()
            w = f"  {calib.width(r) * 100:6.2f} cm" if calib is not None and r is not None else ""
            print(f"raw {r}{w}")
            time.sleep(0.1)
        return 0
    try:
        calib = run_calibration(sensor, samples=args.samples, metadata={"bus": args.bus})
    except (ValueError, RuntimeError) as err:
        print(f"calibration FAILED: {err}", file=sys.stderr)
        return 1
    calib.to_json(args.out)
    print(f"wrote {args.out} ({len(calib.widths)} points, metres)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
