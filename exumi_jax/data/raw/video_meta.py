"""Video timing: container start time (timezone-safe) and per-frame presentation times.

The start time comes from the MP4 ``mvhd`` box: ``creation_time`` counts seconds since
1904-01-01 00:00 UTC, so it is converted with integer arithmetic and never goes through the
machine's local time zone (the reference pipeline's time-zone leak). It has 1 s resolution;
a GoPro file also carries a QuickTime timecode track (``tmcd``: the first frame's number
since midnight), which :func:`video_start` combines with the creation date for a
frame-accurate start. Both are read with the MP4 box parser below (no decoder involved).
Frame times are the decoder's presentation timestamps, not ``index / fps``.
"""

from __future__ import annotations

import logging
import math
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "mp4_creation_time",
    "mp4_timecode",
    "video_start",
    "timecode_on_day",
    "Timecode",
    "set_mp4_creation_time",
    "iter_frames",
    "VideoError",
    "NoStartTime",
    "START_SOURCES",
    "MP4_EPOCH_OFFSET",
]

log = logging.getLogger(__name__)

MP4_EPOCH_OFFSET = 2082844800  # seconds from 1904-01-01 to 1970-01-01, UTC
_CONTAINERS = {b"moov", b"trak", b"mdia", b"udta", b"meta"}
DAY = 86400
START_SOURCES = ("timecode", "creation_time")  # what video_start's second value can be


class VideoError(ValueError):
    pass


class NoStartTime(VideoError):
    """The file is a readable MP4 but gives no start (no creation time in its header)."""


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


def _has_moov(p: Path) -> bool:
    with open(p, "rb") as f:
        return any(kind == b"moov" for kind, _, _ in _boxes(f, 0, p.stat().st_size))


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


@dataclass(frozen=True)
class Timecode:
    """The first frame's timecode, as the ``tmcd`` track stores it.

    ``frame`` counts frames at ``rate`` since 00:00:00:00, i.e. since midnight of the camera's
    clock when the camera writes time of day (GoPro); ``drop_frame`` only changes how it is
    labelled (``HH:MM:SS;FF``), not what it counts.
    """

    frame: int
    rate: Fraction  # frames per second (tmcd timescale / frame duration)
    drop_frame: bool = False
    wrap_24h: bool = True  # the label's hours wrap at 24 (tmcd flag 0x2)

    @property
    def seconds(self) -> float:
        """Seconds since 00:00:00:00: frame number / rate (a GoPro's time of day)."""
        return float(self.frame / self.rate)

    @property
    def label(self) -> str:
        """``HH:MM:SS:FF`` (``;`` before FF when drop-frame), as ffmpeg prints it."""
        fps = (self.rate.numerator + self.rate.denominator // 2) // self.rate.denominator
        n = self.frame
        if self.drop_frame and fps % 30 == 0:  # NTSC drop-frame: skip labels, not frames
            drop, per10 = fps // 30 * 2, fps // 30 * 17982
            d, m = divmod(n, per10)
            n += 9 * drop * d + drop * (max(m - drop, 0) // (per10 // 10))
        hh = n // (fps * 3600)
        hh = hh % 24 if self.wrap_24h else hh
        sep = ";" if self.drop_frame else ":"
        return f"{hh:02d}:{n // (fps * 60) % 60:02d}:{n // fps % 60:02d}{sep}{n % fps:02d}"


def _child(f, span: tuple[int, int], *path: bytes) -> tuple[int, int] | None:
    """Payload span of the first box along ``path`` below ``span``; None when absent."""
    for kind in path:
        span = next(((o, e) for k, o, e in _boxes(f, *span) if k == kind), None)
        if span is None:
            return None
    return span


def _read(f, off: int, n: int) -> bytes:
    f.seek(off)
    raw = f.read(n)
    if len(raw) != n:
        raise VideoError(f"box ends at byte {off + len(raw)}, {n} bytes expected")
    return raw


def _tmcd_track(f, trak: tuple[int, int], size: int) -> Timecode | None:
    """The timecode of one ``tmcd`` track: its sample entry (flags, timescale, frame duration,
    frames per second) and its first sample (a 32-bit frame number). ffmpeg's rules apply:
    a track it would ignore (zero rate, no sample) is ignored, and the frame number is scaled
    by rounded rate / frames per second (60 fps files that count in 30 fps units)."""
    stbl = _child(f, trak, b"mdia", b"minf", b"stbl")
    stsd = stbl and _child(f, stbl, b"stsd")
    if stsd is None or stsd[1] - stsd[0] < 8 + 33 or _read(f, stsd[0] + 12, 4) != b"tmcd":
        return None
    flags, timescale, duration, nb = struct.unpack(">3IB", _read(f, stsd[0] + 28, 13))
    if not (timescale and duration and nb):
        return None
    if (co := _child(f, stbl, b"co64")) is not None:
        width = 8
    elif (co := _child(f, stbl, b"stco")) is not None:
        width = 4
    else:
        return None
    if int.from_bytes(_read(f, co[0] + 4, 4), "big") == 0:
        return None  # no sample
    pos = int.from_bytes(_read(f, co[0] + 8, width), "big")
    if pos + 4 > size:
        raise VideoError(f"timecode sample at byte {pos} is past the end of the file")
    value = int.from_bytes(_read(f, pos, 4), "big")
    rounded = (timescale + duration // 2) // duration
    if nb == timescale // duration:  # frames per second rounded down (ffmpeg ticket 5978)
        nb = rounded
    frame = (2 * value * rounded + nb) // (2 * nb)  # av_rescale, round to nearest
    return Timecode(frame, Fraction(timescale, duration), bool(flags & 1), bool(flags & 2))


def mp4_timecode(path: str | os.PathLike) -> Timecode | None:
    """The first frame's timecode from the MP4's (first) ``tmcd`` track; None without one.

    Raises VideoError naming the file when it is not a readable MP4.
    """
    p = Path(path)
    try:
        with open(p, "rb") as f:
            size = p.stat().st_size
            moov = _child(f, (0, size), b"moov")
            if moov is None:
                return None
            for kind, off, end in _boxes(f, *moov):
                hdlr = _child(f, (off, end), b"mdia", b"hdlr") if kind == b"trak" else None
                if hdlr is not None and hdlr[1] - hdlr[0] >= 12:
                    if _read(f, hdlr[0] + 8, 4) == b"tmcd":
                        return _tmcd_track(f, (off, end), size)
    except (OSError, struct.error, VideoError) as err:
        raise VideoError(f"{p}: cannot read the MP4 timecode track ({err})") from err
    return None


def timecode_on_day(time_of_day: float, creation_time: float) -> float:
    """Unix seconds at ``time_of_day`` (s after 00:00, UTC) on the day that puts it closest to
    ``creation_time``: the creation time's UTC day, or the day before or after it (a take
    started at 23:59:59.67 whose header says 00:00:01 belongs to the day before)."""
    day = math.floor(creation_time / DAY) * DAY
    tod = time_of_day % DAY
    return min((day + k * DAY + tod for k in (-1, 0, 1)), key=lambda t: abs(t - creation_time))


def video_start(path: str | os.PathLike) -> tuple[float, str]:
    """``(unix seconds of presentation time 0, source)``, the most precise start the file has.

    ``source`` is ``"timecode"`` when the file has a timecode track (GoPro): the MP4 creation
    date's UTC day plus the timecode's time of day (first frame number / timecode rate, to the
    frame), on the day before or after when that is closer to the creation time (a take that
    starts just before midnight). Otherwise ``"creation_time"``: the ``mvhd`` creation time,
    UTC, 1 s resolution (:func:`mp4_creation_time`).

    Time zones: the timecode is a time of day on the camera's clock with no zone; it is taken
    as UTC, like the creation time (which cameras write from the same clock). Whatever
    constant offset the camera clock has from the board's (a zone, a clock set wrong) is the
    same for every video of a session and is absorbed by the sweep's latency; what the
    timecode removes is the per-video sub-second offset the 1 s creation time leaves, which
    the latency cannot absorb.

    Raises NoStartTime (a VideoError) naming the file when its header has no creation time
    (the timecode alone has no date), VideoError naming it when it is not a readable MP4.
    """
    p = Path(path)
    created = mp4_creation_time(p)
    tc = mp4_timecode(p)
    if created is None:
        if not _has_moov(p):
            raise NoStartTime(
                f"{p}: no start time: no MP4 header (moov box): not an MP4, or cut short "
                f"before the camera wrote its header"
            )
        extra = f" (its timecode {tc.label} gives the time of day, not the date)" if tc else ""
        raise NoStartTime(f"{p}: no start time: the MP4 header has no creation time{extra}")
    if tc is None:
        return created, "creation_time"
    start = timecode_on_day(tc.seconds, created)
    if abs(start - created) > 3600:
        log.warning(
            "%s: timecode %s is %.0f s from the creation time; the timecode is used",
            p, tc.label, start - created,
        )  # fmt: skip
    return start, "timecode"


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
