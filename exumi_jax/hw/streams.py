"""Chunked, crash-safe stream files of the raw session layout, and per-stream counters.

Layout (docs/design.md): ``streams/<name>/chunk_NNNNNN.npz`` for row streams (pose, gripper) and
``chunk_NNNNNN.mp4`` + ``chunk_NNNNNN.npy`` (board-clock times) for camera streams. A chunk is
written under a temporary name and renamed when complete, so a crash loses at most the open
chunk and never leaves a half-written file under a final name. Memory is bounded by one chunk.

Readers (used by session processing and the recorder tests) return the streams in chunk
order and fail with the file name when a chunk is unreadable or inconsistent.
"""

from __future__ import annotations

import logging
import os
import re
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

__all__ = [
    "StreamCounters",
    "NpzChunkWriter",
    "VideoChunkWriter",
    "list_chunks",
    "read_npz_stream",
    "iter_video_chunk",
    "iter_video_stream",
    "read_video_times",
]

log = logging.getLogger(__name__)
_CHUNK = re.compile(r"^chunk_(\d{6})\.(npz|mp4|npy)$")
_LOG_FIRST = 5  # log the first few drops of each reason, then every 100th


@dataclass
class StreamCounters:
    """What happened to one stream: ``received`` items, ``written`` to disk, ``dropped`` by
    reason (``drops``), ``gaps`` (frames the device skipped), and ``faults`` that stopped it."""

    name: str
    received: int = 0
    written: int = 0
    dropped: int = 0
    gaps: int = 0
    drops: dict[str, int] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    faults: list[dict] = field(default_factory=list)
    dead: bool = False

    def count(self, reason: str, message: str = "") -> None:
        """Count one dropped item; logs the first few of each reason."""
        self.dropped += 1
        n = self.drops[reason] = self.drops.get(reason, 0) + 1
        if n <= _LOG_FIRST or n % 100 == 0:
            log.warning("%s: %s #%d %s", self.name, reason, n, message)

    @property
    def malformed(self) -> int:
        return self.drops.get("malformed", 0)

    def fault(self, message: str) -> None:
        """Record a fault that stopped the stream (``{stream, time, message}``)."""
        self.dead = True
        self.faults.append({"stream": self.name, "time": time.time(), "message": message})
        log.error("%s stream stopped: %s", self.name, message)

    def to_dict(self) -> dict:
        return {
            "received": self.received,
            "written": self.written,
            "dropped": self.dropped,
            "drops": dict(self.drops),
            "gaps": self.gaps,
            "dead": self.dead,
            **self.extra,
        }


def _replace_atomic(tmp: Path, final: Path) -> None:
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, final)


def list_chunks(directory: str | os.PathLike, ext: str) -> list[Path]:
    """Complete chunk files ``chunk_NNNNNN.<ext>`` of a stream, in chunk order."""
    d = Path(directory)
    if not d.is_dir():
        return []
    found = []
    for p in d.iterdir():
        m = _CHUNK.match(p.name)
        if m and m.group(2) == ext:
            found.append((int(m.group(1)), p))
    return [p for _, p in sorted(found)]


class NpzChunkWriter:
    """Writes rows ``append(time=..., **fields)`` to ``chunk_NNNNNN.npz`` every ``chunk_s``.

    ``dtypes`` fixes each field's dtype (e.g. ``{"time": np.float64, "raw": np.uint16}``).
    Thread-safe: one lock around append/flush.
    """

    def __init__(self, directory: str | os.PathLike, dtypes: dict[str, Any], chunk_s: float = 5.0):
        if "time" not in dtypes:
            raise ValueError("a stream needs a 'time' field")
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.dtypes, self.chunk_s = dtypes, chunk_s
        self.index = len(list_chunks(self.dir, "npz"))  # never overwrite an earlier chunk
        self._rows: dict[str, list] = {k: [] for k in dtypes}
        self._t0: float | None = None
        self._lock = threading.Lock()
        self.rows_written = 0

    def append(self, **row: Any) -> None:
        if row.keys() != self.dtypes.keys():
            raise KeyError(f"{self.dir}: row fields {sorted(row)} != {sorted(self.dtypes)}")
        with self._lock:
            for k, v in row.items():
                self._rows[k].append(v)
            t = float(row["time"])
            self._t0 = t if self._t0 is None else self._t0
            if t - self._t0 >= self.chunk_s:
                self._flush_locked()

    def flush(self) -> None:
        with self._lock:
            self._flush_locked()

    def _flush_locked(self) -> None:
        n = len(self._rows["time"])
        if n == 0:
            return
        arrays = {k: np.asarray(v, dtype=self.dtypes[k]) for k, v in self._rows.items()}
        final = self.dir / f"chunk_{self.index:06d}.npz"
        tmp = self.dir / f".{final.name}.tmp"
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        _replace_atomic(tmp, final)
        self.index += 1
        self.rows_written += n
        self._rows = {k: [] for k in self.dtypes}
        self._t0 = None

    close = flush


class VideoChunkWriter:
    """Writes camera frames to ``chunk_NNNNNN.mp4`` with their times in ``chunk_NNNNNN.npy``.

    Frames are ``(H, W, 3)`` uint8 BGR (OpenCV order), all of one size. The mp4 is written under
    a ``.part`` name; at chunk close the times are written, then both are renamed, times last:
    a chunk counts as complete when its ``.npy`` exists.
    """

    def __init__(
        self, directory: str | os.PathLike, fps: float, chunk_s: float = 5.0, fourcc: str = "mp4v"
    ):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.fps, self.chunk_s, self.fourcc = fps, chunk_s, fourcc
        self.index = len(list_chunks(self.dir, "npy"))
        self._writer: cv2.VideoWriter | None = None
        self._times: list[float] = []
        self._size: tuple[int, int] | None = None
        self.frames_written = 0

    def _paths(self) -> tuple[Path, Path]:
        return self.dir / f"chunk_{self.index:06d}.mp4", self.dir / f"chunk_{self.index:06d}.npy"

    def append(self, frame: np.ndarray, t: float) -> None:
        h, w = frame.shape[:2]
        if self._size is None:
            if w % 2 or h % 2:  # MPEG-4 would silently crop the last row/column
                raise ValueError(f"{self.dir}: frame size {(w, h)} must be even for {self.fourcc}")
            self._size = (w, h)
        elif self._size != (w, h):
            raise ValueError(f"{self.dir}: frame size {(w, h)} != stream size {self._size}")
        if self._writer is None:
            mp4, _ = self._paths()
            part = mp4.with_name(f".{mp4.stem}.part.mp4")
            self._writer = cv2.VideoWriter(
                str(part), cv2.VideoWriter_fourcc(*self.fourcc), self.fps, self._size
            )
            if not self._writer.isOpened():
                raise RuntimeError(f"{part}: OpenCV cannot open a {self.fourcc} video writer")
            self._part = part
        self._writer.write(np.ascontiguousarray(frame, np.uint8))
        self._times.append(float(t))
        if self._times[-1] - self._times[0] >= self.chunk_s:
            self.flush()

    def flush(self) -> None:
        if self._writer is None:
            return
        self._writer.release()
        mp4, npy = self._paths()
        tmp = npy.with_name(f".{npy.name}.tmp")
        with open(tmp, "wb") as f:
            np.save(f, np.asarray(self._times, np.float64))
        _replace_atomic(self._part, mp4)
        _replace_atomic(tmp, npy)
        self.frames_written += len(self._times)
        self.index += 1
        self._writer, self._times = None, []

    close = flush


def read_npz_stream(directory: str | os.PathLike) -> dict[str, np.ndarray]:
    """All complete chunks of a row stream, concatenated in chunk order."""
    chunks = list_chunks(directory, "npz")
    if not chunks:
        raise FileNotFoundError(f"{directory}: no chunk_NNNNNN.npz files")
    parts: list[dict[str, np.ndarray]] = []
    for p in chunks:
        try:
            with np.load(p) as z:
                parts.append({k: z[k] for k in z.files})
        except Exception as err:  # noqa: BLE001 - name the file at fault
            raise ValueError(f"{p}: unreadable stream chunk ({err})") from err
        if parts[-1].keys() != parts[0].keys():
            raise ValueError(f"{p}: fields {sorted(parts[-1])} differ from {chunks[0].name}")
    return {k: np.concatenate([c[k] for c in parts]) for k in parts[0]}


def read_video_times(directory: str | os.PathLike) -> list[tuple[Path, np.ndarray]]:
    """``(mp4 path, times (N,) float64)`` for every complete camera chunk, in order."""
    out = []
    for npy in list_chunks(directory, "npy"):
        mp4 = npy.with_suffix(".mp4")
        if not mp4.exists():
            raise FileNotFoundError(f"{npy}: times without their video {mp4.name}")
        out.append((mp4, np.load(npy)))
    return out


def iter_video_chunk(mp4: Path, times: np.ndarray) -> Iterator[tuple[float, np.ndarray]]:
    """Yield ``(time, frame (H, W, 3) uint8 BGR)`` of one camera chunk; raises naming the chunk
    when its video holds fewer or more frames than its times."""
    cap = cv2.VideoCapture(str(mp4))
    try:
        n = 0
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            if n >= len(times):
                raise ValueError(f"{mp4}: more frames than the {len(times)} times")
            yield float(times[n]), frame
            n += 1
        if n != len(times):
            raise ValueError(f"{mp4}: {n} frames decoded, {len(times)} times recorded")
    finally:
        cap.release()


def iter_video_stream(directory: str | os.PathLike) -> Iterator[tuple[float, np.ndarray]]:
    """Yield ``(board time s, frame (H, W, 3) uint8 BGR)`` over a camera stream, streaming."""
    for mp4, times in read_video_times(directory):
        yield from iter_video_chunk(mp4, times)
