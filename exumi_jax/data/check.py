"""Check a dataset: cheap structural checks, or a full read of every value.

``check_dataset(path)`` checks the structure: every metadata file (``.zgroup``, ``.zarray``,
``.zattrs``) parses, every folder under ``data/`` is an array, the required keys are there,
``episode_ends`` commits at least one episode and no empty one, every chunk of every committed
frame is present and as long as its header says (Blosc) or one uncompressed chunk, the schema
shapes and dtypes; and the low-dimensional values (finite, within ``schema.VALUE_RANGES``,
timestamps non-decreasing within each episode). ``full=True`` also reads every episode
completely (every chunk decoded), validates it against the episode schema (strictly increasing
timestamps) and measures the tactile activity. Problems are collected, not raised: one run
lists all of them, one line each, naming the file, array, chunk, key or episode at fault.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from exumi_jax.data.schema import EPISODE_KEYS, EpisodeValidationError, validate_episode
from exumi_jax.data.stats import _tactile_scale, active_shares
from exumi_jax.data.store import WRITER, DatasetStore, StoreError, open_dataset
from exumi_jax.data.zarr_backend import describe_error, open_zarr_store

__all__ = ["DatasetReport", "check_dataset", "format_dataset_report"]

_METADATA = (".zgroup", ".zarray", ".zattrs")


@dataclass
class DatasetReport:
    """What :func:`check_dataset` found. ``ok`` when ``problems`` is empty."""

    path: str
    full: bool
    episodes: int = 0
    frames: int = 0
    duration_s: float = float("nan")
    fps: float | None = None
    keys: dict[str, str] = field(default_factory=dict)  # key -> "uint8 (N, 64, 64, 3)"
    lengths: tuple[int, int, float] = (0, 0, 0.0)  # min, max, mean frames per episode
    active_share: float | None = None  # share of active frames (full check with tactile)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, problem: str) -> None:
        """Record one problem as one line (a repeat of the same line is dropped)."""
        line = " ".join(str(problem).split())
        if line not in self.problems:
            self.problems.append(line)


def check_dataset(
    path: str | os.PathLike,
    full: bool = False,
    pixel_threshold: float = 10.0,
    share_threshold: float = 0.01,
    progress: bool = True,
) -> DatasetReport:
    """Check the dataset at ``path``; see the module docstring. Never writes anything."""
    path = Path(path)
    report = DatasetReport(str(path), full)
    if not path.exists():
        report.add(f"no dataset at {path}")
        return report
    broken = _check_metadata(path, report)
    try:
        ds = open_dataset(path)
    except FileNotFoundError as err:
        report.add(str(err))
        return report
    except StoreError as err:
        if not any(f" {key} " in f" {err} " for key in broken):  # else listed already
            report.add(str(err))
        try:  # a missing chunk: keep going, so the full read names every episode at fault
            ds = open_dataset(path, check_chunks=False)
        except StoreError:
            return report
    try:
        _check(ds, report, full, pixel_threshold, share_threshold, progress)
    except Exception as err:  # noqa: BLE001 - a check that breaks is a problem to list, not a crash
        report.add(f"{path}: the check stopped early ({describe_error(err)})")
    finally:
        ds.close()
    return report


def _check(
    ds: DatasetStore,
    report: DatasetReport,
    full: bool,
    pixel_threshold: float,
    share_threshold: float,
    progress: bool,
) -> None:
    _describe(ds, report)
    _check_structure(ds, report)
    for problem in ds.chunk_file_problems():
        report.add(problem)
    for key in ds.keys:  # one key at a time: a bad key does not hide the others
        if ds.array(key).ndim > 2:
            continue
        try:
            ds.lowdim([key])
        except StoreError as err:
            report.add(str(err))
    if full:
        _full_read(ds, report, pixel_threshold, share_threshold, progress)


def _check_metadata(path: Path, report: DatasetReport) -> set[str]:
    """Every metadata file of the root, ``data/``, ``meta/`` and their arrays parses as JSON,
    and every folder under ``data/`` is an array (a lost ``.zarray`` hides one from zarr).
    Returns the keys of the broken metadata files."""
    broken: set[str] = set()
    try:
        store = open_zarr_store(path, "r")
    except Exception as err:  # noqa: BLE001 - the open names what is wrong
        report.add(f"{path}: cannot open as a zarr store ({describe_error(err)})")
        return broken
    try:
        nodes = ["", "data", "meta"]
        for group in ("data", "meta"):
            nodes += [f"{group}/{name}" for name in _listdir(store, group)]
        for node in nodes:
            for name in _METADATA:
                key = f"{node}/{name}" if node else name
                if not _check_json(store, path, key, report):
                    broken.add(key)
        for name in _listdir(store, "data"):
            inner = set(_listdir(store, f"data/{name}", hidden=True))
            if not inner & {".zarray", ".zgroup"}:
                report.add(
                    f"{path}: data/{name} has no .zarray (its metadata is lost): the array "
                    "cannot be read"
                )
    finally:
        if hasattr(store, "close"):
            store.close()
    return broken


def _listdir(store: Any, prefix: str, hidden: bool = False) -> list[str]:
    """Names under ``prefix`` (without the ``.z*`` metadata files unless ``hidden``)."""
    try:
        names = store.listdir(prefix)
    except (OSError, KeyError):
        return []
    return sorted(n for n in names if hidden or not n.startswith("."))


def _check_json(store: Any, path: Path, key: str, report: DatasetReport) -> bool:
    """False (and a problem listed) when metadata file ``key`` exists and is not a JSON
    object."""
    try:
        raw = store[key]
    except KeyError:
        return True
    except Exception as err:  # noqa: BLE001 - an unreadable file is listed with its name
        report.add(f"{path}: {key} cannot be read ({describe_error(err)})")
        return False
    try:
        value = json.loads(raw)
    except ValueError as err:
        report.add(f"{path}: {key} is not valid JSON ({describe_error(err)})")
        return False
    if not isinstance(value, dict):
        report.add(f"{path}: {key} is not a JSON object")
        return False
    return True


def _required_keys(ds: DatasetStore, attrs: dict[str, Any]) -> tuple[str, ...]:
    """The keys the dataset must hold: its ``required_keys`` attribute (imports record what
    they had), else every schema key for a dataset this code wrote, else the schema keys it
    has (a UMI store read as it is)."""
    req = attrs.get("required_keys")
    if req is not None:
        return tuple(req)
    if attrs.get("written_by") == WRITER:
        return tuple(EPISODE_KEYS)
    return tuple(k for k in EPISODE_KEYS if k in ds.keys)


def _check_structure(ds: DatasetStore, report: DatasetReport) -> None:
    try:
        attrs = ds.attrs
    except StoreError as err:
        report.add(str(err))
        attrs = {}
    missing = [k for k in _required_keys(ds, attrs) if k not in ds.keys]
    if missing and (ds.keys or ds.num_episodes):  # arrays are created with the first episode
        report.add(f"{ds.path}: required array(s) {', '.join(f'data/{k}' for k in missing)} absent")
    if ds.num_episodes == 0:
        report.add(f"{ds.path}: meta/episode_ends commits no episodes (an empty dataset)")
    ends = ds.episode_ends
    for i in np.nonzero(ds.episode_lengths == 0)[0]:
        report.add(
            f"{ds.path}: meta/episode_ends: episode {int(i)} is empty (it ends at frame "
            f"{int(ends[i])}, where episode {int(i) - 1} ends)"
        )


def _describe(ds: DatasetStore, report: DatasetReport) -> None:
    report.episodes, report.frames = ds.num_episodes, ds.num_frames
    try:
        report.fps = ds.attrs.get("fps")
    except StoreError:
        pass  # reported by the structural check
    for key, (shape, dtype) in sorted(ds.frame_spec().items()):
        report.keys[key] = f"{np.dtype(dtype)} (N, {', '.join(map(str, shape))})".replace(
            ", )", ")"
        )
    lengths = ds.episode_lengths
    if len(lengths):
        report.lengths = (int(lengths.min()), int(lengths.max()), float(lengths.mean()))
    if "timestamp" in ds.keys and ds.num_frames:
        try:
            ts = ds.lowdim(["timestamp"])["timestamp"]
            full = lengths > 0
            ends = ds.episode_ends[full]
            report.duration_s = float(np.sum(ts[ends - 1] - ts[ends - lengths[full]]))
        except StoreError:
            pass  # reported by the low-dim check


def _episode_problems(ds: DatasetStore, i: int) -> list[str]:
    """Every read problem of episode ``i``: key by key, and a failing key chunk by chunk, so
    one bad chunk does not hide the next."""
    e0, e1 = ds.episode_bounds(i)
    out = []
    for key in ds.keys:
        try:
            ds.frames(i, keys=[key])
            continue
        except StoreError as err:
            whole = str(err)
        step = ds.array(key).chunks[0]
        found = []
        lo = e0
        while lo < e1:
            hi = min(e1, (lo // step + 1) * step)
            try:
                ds.frames(i, lo - e0, hi - e0, keys=[key])
            except StoreError as err:
                found.append(str(err))
            lo = hi
        out += found or [whole]  # a problem across chunks (timestamps) shows only whole
    return out


def _full_read(
    ds: DatasetStore,
    report: DatasetReport,
    pixel_threshold: float,
    share_threshold: float,
    progress: bool,
) -> None:
    try:
        required = ds.attrs.get("required_keys")
    except StoreError:
        required = None
    required = (
        tuple(k for k in required if k in ds.keys)  # an absent one is already listed
        if required is not None
        else tuple(k for k in EPISODE_KEYS if k in ds.keys)
    )
    try:
        scale = _tactile_scale(ds)
    except StoreError:  # broken attributes (listed): no scale, no activity
        scale = None
    active, counted = 0, 0
    for i in tqdm(range(ds.num_episodes), desc="check", unit="episode", disable=not progress):
        if ds.episode_length(i) == 0:
            continue  # listed by the structural check
        try:
            ep = ds.episode(i)
        except StoreError:
            for problem in _episode_problems(ds, i):
                if problem not in report.problems:  # the low-dim check may have named it
                    report.add(f"episode {i}: {problem}")
            continue
        try:
            validate_episode(ep, where=f"{ds.path}: episode {i}", required=required)
        except EpisodeValidationError as err:
            report.add(str(err))
        if "tactile_combined" in ep and scale is not None:
            shares = active_shares(ep["tactile_combined"], pixel_threshold, scale)
            active += int((shares > share_threshold).any(axis=1).sum())
            counted += len(shares)
    if counted:
        report.active_share = active / counted


def format_dataset_report(report: DatasetReport) -> str:
    """A short printable summary (episodes, frames, keys, active share, problems)."""
    lo, hi, mean = report.lengths
    lines = [
        f"dataset   {report.path}",
        f"episodes  {report.episodes}   frames {report.frames}   "
        f"({lo}..{hi} per episode, mean {mean:.0f})",
    ]
    if np.isfinite(report.duration_s):
        fps = f" at {report.fps:g} Hz" if report.fps else ""
        lines.append(f"duration  {report.duration_s:.1f} s{fps}")
    lines += [f"  {k:<28} {v}" for k, v in report.keys.items()]
    if report.active_share is not None:
        lines.append(f"active    {report.active_share:.1%} of frames")
    check = "full read" if report.full else "structure + low-dim values"
    if report.ok:
        lines.append(f"ok ({check})")
    else:
        lines.append(f"{len(report.problems)} problem(s) ({check}):")
        lines += [f"  - {p}" for p in report.problems[:50]]
        if len(report.problems) > 50:
            lines.append(f"  ... and {len(report.problems) - 50} more")
    return "\n".join(lines)
