"""Video timing: container start time (timezone-safe) and per-frame presentation times.

The start time comes from the MP4 ``mvhd`` box: ``creation_time`` counts seconds since
1904-01-01 00:00 UTC, so it is converted with integer arithmetic and never goes through the
machine's local time zone (the reference pipeline's time-zone leak). Frame times are the
decoder's presentation timestamps, not ``index / fps``.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "mp4_creation_time",
    "set_mp4_creation_time",
    "iter_frames",
    "VideoError",
    "MP4_EPOCH_OFFSET",
]

MP4_EPOCH_OFFSET = 2082844800  # seconds from 1904-01-01 to 1970-01-01, UTC
_CONTAINERS = {b"moov", b"trak", b"mdia", b"udta", b"meta"}


class VideoError(ValueError):
    pass


def _boxes(f, start: int, end: int) -> Iterator[tuple[bytes, int, int]]:
    """``(type, payload offset, payload end)`` of the boxes in ``[start, end)``."""
    pos = start
    while pos + 8 <= end:
        f.seek(pos)
        size, kind = struct.unpack(">I4s", f.read(8))
        header = 8
        if size == 1:
            size = struct.unpack(">Q", f.read(8))[0]
            header = 16
        elif size == 0:
            size = end - pos
        if size < header:
            raise VideoError(f"corrupt MP4 box {kind!r} at byte {pos}")
        yield kind, pos + header, min(pos + size, end)
        pos += size


def _find_mvhd(f, size: int) -> int | None:
    for kind, off, end in _boxes(f, 0, size):
        if kind == b"moov":
            for k2, off2, _ in _boxes(f, off, end):
                if k2 == b"mvhd":
                    return off2
    return None


def mp4_creation_time(path: str | os.PathLike) -> float | None:
    """Unix seconds (UTC) of the MP4's ``mvhd`` creation time; None when unset (0) or absent.

    Raises VideoError naming the file when it is not a readable MP4.
    """
    p = Path(path)
    try:
        with open(p, "rb") as f:
            off = _find_mvhd(f, p.stat().st_size)
            if off is None:
                return None
            f.seek(off)
            version = f.read(1)[0]
            f.seek(off + 4)
            raw = f.read(8 if version == 1 else 4)
            value = int.from_bytes(raw, "big")
    except (OSError, struct.error, IndexError, VideoError) as err:
        raise VideoError(f"{p}: cannot read the MP4 header ({err})") from err
    return None if value == 0 else float(value - MP4_EPOCH_OFFSET)


def set_mp4_creation_time(path: str | os.PathLike, unix_s: int) -> None:
    """Write ``mvhd`` creation/modification time in place (for generated fixtures only)."""
    p = Path(path)
    with open(p, "r+b") as f:
        off = _find_mvhd(f, p.stat().st_size)
        if off is None:
            raise VideoError(f"{p}: no moov/mvhd box")
        f.seek(off)
        version = f.read(1)[0]
        n = 8 if version == 1 else 4
        value = (int(unix_s) + MP4_EPOCH_OFFSET).to_bytes(n, "big")
        f.seek(off + 4)
        f.write(value + value)  # creation_time, modification_time


def iter_frames(path: str | os.PathLike) -> Iterator[tuple[float, np.ndarray]]:
    """Yield ``(presentation time s from the video start, frame (H, W, 3) uint8 BGR)``.

    Raises VideoError naming the file when it cannot be opened or yields no frame.
    """
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise VideoError(f"{path}: cannot open the video")
    n = 0
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            # POS_MSEC after read() is the PTS of the frame just decoded
            yield cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0, frame
            n += 1
    finally:
        cap.release()
    if n == 0:
        raise VideoError(f"{path}: no decodable frame (corrupt or truncated video)")
