"""AS5600 magnetic encoder (gripper width) and its calibration to metres.

The AS5600 sits on I2C (address 0x36); its 12-bit RAW ANGLE is registers 0x0C (high nibble) and
0x0D (low byte). The bus is injected (``smbus2.SMBus`` on the board, a fake in tests). A reading
of 0 is a valid angle; I/O errors are retried, counted and logged, never fatal.

The gripper's travel can cross the 4095 -> 0 wrap of the 12-bit reading, so the calibration
unwraps its table and every query: ``width(raw)`` maps a reading (or an array of readings) to
metres; readings outside the calibrated range are clamped to it and flagged.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

__all__ = ["AS5600", "GripperCalibration", "I2CBus", "ADDRESS", "RAW_ANGLE_REG", "FULL_TURN"]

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
