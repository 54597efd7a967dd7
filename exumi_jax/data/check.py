"""Check a dataset: cheap structural checks, or a full read of every value.

``check_dataset(path)`` opens the store (every chunk of every committed frame present, schema
shapes and dtypes, ``episode_ends`` consistent) and checks the low-dimensional values (finite);
``full=True`` also reads every episode completely, validates it against the episode schema
(finite values, strictly increasing timestamps) and measures the tactile activity. Problems are
collected, not raised, so one run lists all of them with the episode and key at fault.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from exumi_jax.data.schema import EPISODE_KEYS, EpisodeValidationError, validate_episode
from exumi_jax.data.stats import _tactile_scale, active_shares
from exumi_jax.data.store import DatasetStore, StoreError, open_dataset

__all__ = ["DatasetReport", "check_dataset", "format_dataset_report"]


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
    try:
        ds = open_dataset(path)
    except FileNotFoundError as err:
        report.problems.append(str(err))
        return report
    except StoreError as err:
        report.problems.append(str(err))
        try:  # a missing chunk: keep going, so the full read names every episode at fault
            ds = open_dataset(path, check_chunks=False)
        except StoreError:
            return report
    _describe(ds, report)
    lowdim = [k for k in ds.keys if ds.array(k).ndim <= 2]
    try:
        ds.lowdim(lowdim)
    except StoreError as err:
        report.problems.append(str(err))
    if full:
        _full_read(ds, report, pixel_threshold, share_threshold, progress)
    return report


def _describe(ds: DatasetStore, report: DatasetReport) -> None:
    report.episodes, report.frames = ds.num_episodes, ds.num_frames
    report.fps = ds.attrs.get("fps")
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
            starts = np.concatenate([[0], ds.episode_ends[:-1]])
            report.duration_s = float(np.sum(ts[ds.episode_ends - 1] - ts[starts]))
        except StoreError:
            pass  # reported by the low-dim check


def _full_read(
    ds: DatasetStore,
    report: DatasetReport,
    pixel_threshold: float,
    share_threshold: float,
    progress: bool,
) -> None:
    required = ds.attrs.get("required_keys")
    required = (
        tuple(required) if required is not None else tuple(k for k in EPISODE_KEYS if k in ds.keys)
    )
    scale = _tactile_scale(ds)
    active, counted = 0, 0
    for i in tqdm(range(ds.num_episodes), desc="check", unit="episode", disable=not progress):
        try:
            ep = ds.episode(i)
        except StoreError as err:
            report.problems.append(f"episode {i}: {err}")
            continue
        try:
            validate_episode(ep, where=f"episode {i}", required=required)
        except EpisodeValidationError as err:
            report.problems.append(str(err))
        if "tactile_combined" in ep:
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
