"""The run's ``metrics.jsonl`` across restarts: :func:`trim_metrics` (resume from step S: drop
the rows after S, which the resumed run logs again) and :func:`set_aside_metrics` (fresh start:
keep an old ``metrics.jsonl`` under another name)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

__all__ = ["trim_metrics", "set_aside_metrics"]


def trim_metrics(run_dir: str | Path, step: int) -> int:
    """Drop the rows of ``run_dir/metrics.jsonl`` after ``step`` (and unreadable lines, e.g. a
    half-written last one); returns how many were dropped. The file is replaced atomically."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        return 0
    keep, dropped = [], 0
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
            ok = int(row["step"]) <= step
        except (ValueError, KeyError, TypeError):
            ok = False
        if ok:
            keep.append(line + "\n")
        else:
            dropped += 1
    if dropped:
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text("".join(keep))
        os.replace(tmp, path)
    return dropped


def set_aside_metrics(run_dir: str | Path) -> Path | None:
    """On a fresh start, rename an existing ``metrics.jsonl`` to ``metrics.<its mtime>.jsonl``
    (never overwriting); returns the new path, or None when there was none."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        return None
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(path.stat().st_mtime))
    dest = path.with_name(f"metrics.{stamp}.jsonl")
    n = 1
    while dest.exists():
        dest = path.with_name(f"metrics.{stamp}-{n}.jsonl")
        n += 1
    os.replace(path, dest)
    return dest
