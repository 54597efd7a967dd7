"""Plots shared by the notebooks, the training logger's eval panels, the latency calibration and
the sweep table: the 9DTact colour map, tactile panels, episode curves, histograms, bar charts.

Every ``*_figure`` function returns a :class:`matplotlib.figure.Figure` built without pyplot (no
GUI backend, no global figure list, so training code and headless machines need nothing);
:func:`save_figure` writes one, and a notebook shows one with ``display(fig)``. Imports numpy and
matplotlib only: any layer of the package may draw.

Tactile images are the dataset's 3-channel representation ``[grey, brighter, darker]``
(``(..., H, W, 3)``, uint8 or float in [0, 1]); they are drawn in the 9DTact style, red = darker
than the reference (a concave press), green = brighter (a convex bulge).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "tactile_rgb",
    "tactile_float",
    "save_figure",
    "prediction_figure",
    "episode_figure",
    "activity_figure",
    "latency_figure",
    "demo_timeline_figure",
    "step_mse_figure",
    "metric_curves_figure",
    "ablation_figure",
]

LEGEND = "red = concave press, green = convex bulge"


def tactile_rgb(img: np.ndarray) -> np.ndarray:
    """The 9DTact colour map: ``(..., H, W, 3)`` [grey, brighter, darker] -> RGB with R = darker
    (pressed in), G = brighter (bulge), B = 0. Keeps the dtype (uint8 or float)."""
    out = np.zeros_like(img)
    out[..., 0] = img[..., 2]
    out[..., 1] = img[..., 1]
    return out


def tactile_float(img: np.ndarray) -> np.ndarray:
    """:func:`tactile_rgb` as float RGB in [0, 1] (uint8 input is divided by 255)."""
    rgb = tactile_rgb(np.asarray(img))
    if rgb.dtype == np.uint8:
        return rgb.astype(np.float32) / 255.0
    return np.clip(rgb.astype(np.float32), 0.0, 1.0)


def _figure(width: float, height: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height))


def _image(ax, img: np.ndarray, title: str | None = None, fontsize: int = 8) -> None:
    ax.imshow(img, interpolation="nearest")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=fontsize)


def save_figure(fig, path: str | Path, dpi: int = 100) -> Path:
    """Write ``fig`` (PNG, or the format of the suffix), creating the folder; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


def prediction_figure(
    pred: np.ndarray,
    true: np.ndarray,
    history: np.ndarray,
    rows: int = 4,
    title: str = f"TPP: {LEGEND}",
    extra: Mapping[str, np.ndarray] | None = None,
):
    """Per chunk (one row each, at most ``rows``): the history frames, the true future, the
    predicted future, then every ``extra`` prediction (e.g. with shuffled actions).

    ``history`` ``(B, Th, H, W, 3)``, ``true`` / ``pred`` / each extra ``(B, Tf, H, W, 3)``."""
    extra = dict(extra or {})
    rows = min(rows, len(pred))
    groups = [("h", history, "h{}"), ("true", true, "true+{}"), ("pred", pred, "pred+{}")]
    groups += [(name, p, name + "+{}") for name, p in extra.items()]
    cols = sum(g[1].shape[1] for g in groups)
    fig = _figure(1.2 * cols, 1.3 * rows + 0.3)
    axes = fig.subplots(rows, cols, squeeze=False)
    for r in range(rows):
        c = 0
        for kind, frames, fmt in groups:
            for i in range(frames.shape[1]):
                label = fmt.format(i) if kind == "h" else fmt.format(i + 1)
                _image(axes[r, c], tactile_float(frames[r, i]), label if r == 0 else None, 7)
                c += 1
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    return fig


def episode_figure(
    lowdim: Mapping[str, np.ndarray],
    frame: int,
    rgb: np.ndarray,
    tactile: np.ndarray,
    title: str = "",
):
    """One frame of an episode (wrist camera, left and right pad) above the TCP position and the
    gripper width over the whole episode, a cursor at ``frame``.

    ``lowdim``: the episode's ``timestamp`` (N,) s, ``robot0_eef_pos`` (N, 3) m and
    ``robot0_gripper_width`` (N, 1) m; ``rgb`` (H, W, 3) uint8 and ``tactile`` (Ht, 2 Wt, 3)
    (left | right, our channel order) are that frame's images."""
    t = np.asarray(lowdim["timestamp"], np.float64)
    t = t - t[0]
    n = len(t)
    if not 0 <= frame < n:
        raise IndexError(f"frame {frame} is outside the episode's {n} frames")
    tactile = np.asarray(tactile)
    half = tactile.shape[1] // 2
    fig = _figure(10, 6)
    grid = fig.add_gridspec(2, 3, height_ratios=[1.2, 1])
    panels = [("wrist camera", np.asarray(rgb)), ("left pad", tactile_float(tactile[:, :half]))]
    panels.append(("right pad", tactile_float(tactile[:, half:])))
    for i, (name, img) in enumerate(panels):
        _image(fig.add_subplot(grid[0, i]), img, name, 9)
    pos = np.asarray(lowdim["robot0_eef_pos"], np.float64)
    ax = fig.add_subplot(grid[1, :2])
    for k, axis in enumerate("xyz"):
        ax.plot(t, (pos[:, k] - pos[0, k]) * 100, label=f"{axis} - {axis}0")
    ax.axvline(t[frame], color="k", lw=0.8)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("TCP position (cm)")
    ax.legend(fontsize=7, loc="upper left")
    ax = fig.add_subplot(grid[1, 2])
    ax.plot(t, np.asarray(lowdim["robot0_gripper_width"], np.float64).reshape(n) * 1000)
    ax.axvline(t[frame], color="k", lw=0.8)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("gripper width (mm)")
    fig.suptitle(f"{title} frame {frame} / {n} at {t[frame]:.2f} s; pads: {LEGEND}", fontsize=9)
    fig.tight_layout()
    return fig


def activity_figure(
    frame_shares: np.ndarray, chunk_shares: np.ndarray, share_threshold: float, bins: int = 40
):
    """Histograms of the active-pixel share per frame and per chunk, the activity threshold
    drawn. ``frame_shares`` (N,), ``chunk_shares`` (M,): shares in [0, 1]."""
    fig = _figure(10, 3.2)
    axes = fig.subplots(1, 2)
    for ax, values, what in ((axes[0], frame_shares, "frame"), (axes[1], chunk_shares, "chunk")):
        values = np.asarray(values, np.float64)
        active = float(np.mean(values > share_threshold)) if len(values) else 0.0
        ax.hist(values, bins=bins, range=(0.0, max(float(values.max(initial=0.0)), 1e-3)))
        ax.axvline(
            share_threshold, color="tab:red", ls="--", label=f"threshold {share_threshold:g}"
        )
        ax.set_yscale("log")
        ax.set_xlabel(f"active-pixel share per {what} (the more active pad)")
        ax.set_ylabel("count")
        ax.set_title(f"{len(values)} {what}s, {active:.1%} active", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def _zscore(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return (v - v.mean()) / (v.std() + 1e-12)


def latency_figure(
    cam_t: np.ndarray,
    cam_x: np.ndarray,
    ar_t: np.ndarray,
    ar_x: np.ndarray,
    latency_s: float,
    sign: int,
    coarse: Mapping[str, Sequence[float]],
):
    """The latency fit: the marker track (camera) against the AR pose axis before and after the
    shift, and the cost curve over the coarse latency grid. Times (s), ``coarse``: the fit's
    ``{"latency_s": grid, "mse": costs}`` (a cost < 0 marks a latency without overlap)."""
    cam_t, ar_t = np.asarray(cam_t, np.float64), np.asarray(ar_t, np.float64)
    ar_x = np.asarray(ar_x, np.float64)
    t0 = cam_t[0]
    fig = _figure(10, 8)
    axes = fig.subplots(3, 1)
    for ax, d, title in (
        (axes[0], 0.0, "before: board clock as is"),
        (axes[1], latency_s, f"after: AR shifted by latency {latency_s * 1e3:.2f} ms"),
    ):
        sel = (ar_t - d >= cam_t[0] - 1) & (ar_t - d <= cam_t[-1] + 1)
        ax.plot(cam_t - t0, _zscore(cam_x), ".", ms=3, label="camera (marker x)")
        ax.plot(ar_t[sel] - d - t0, sign * _zscore(ar_x[sel]), lw=1, label="AR pose")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("camera time (s)")
        ax.legend(loc="upper right", fontsize=8)
    g = np.asarray(coarse["latency_s"], np.float64)
    c = np.asarray(coarse["mse"], np.float64)
    axes[2].plot(g[c >= 0], c[c >= 0])
    axes[2].axvline(latency_s, color="r", lw=1)
    axes[2].set_xlabel("latency (s)")
    axes[2].set_ylabel("MSE of z-scored signals")
    fig.tight_layout()
    return fig


def demo_timeline_figure(demos: Sequence[Mapping[str, Any]], title: str = ""):
    """Each demo of a session on the camera clock (``start`` .. ``start + seconds``), green kept,
    red dropped, with the reason. ``demos``: the rows of a session report (``video``, ``kept``,
    ``reason``, ``start`` (unix s or None), ``seconds``). Demos without a start are stacked
    after the others, one second apart."""
    starts = [d.get("start") for d in demos]
    known = [s for s in starts if s is not None]
    t0 = min(known) if known else 0.0
    fig = _figure(10, 0.45 * len(demos) + 1.2)
    ax = fig.add_subplot()
    cursor = max((s - t0 + d.get("seconds", 0.0) for s, d in zip(starts, demos, strict=True)
                  if s is not None), default=0.0) + 1.0  # fmt: skip
    for i, d in enumerate(demos):
        s = d.get("start")
        x = cursor if s is None else s - t0
        w = max(float(d.get("seconds") or 0.0), 0.2)
        if s is None:
            cursor += w + 1.0
        ax.barh(i, w, left=x, color="tab:green" if d["kept"] else "tab:red", alpha=0.8)
        label = "kept" if d["kept"] and not d.get("reason") else d.get("reason", "")
        ax.text(x + w + 0.2, i, label[:90], va="center", fontsize=7)
    ax.set_yticks(range(len(demos)), [d["video"] for d in demos], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("time since the first demo's start (s)")
    kept = sum(bool(d["kept"]) for d in demos)
    ax.set_title(f"{title} {kept} / {len(demos)} demos kept (green), dropped in red", fontsize=9)
    ax.set_xlim(0, cursor + 0.6 * cursor + 5)
    fig.tight_layout()
    return fig


def _curves(x_of, curves: Mapping[str, Sequence[float]], xlabel: str, ylabel: str, width: float):
    fig = _figure(width, 3.2)
    ax = fig.add_subplot()
    for name, values in curves.items():
        ax.plot(x_of(len(values)), np.asarray(values, np.float64), "o-", ms=4, label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def step_mse_figure(curves: Mapping[str, Sequence[float]], ylabel: str = "pixel MSE"):
    """MSE per future step (1-based on the x axis), one line per named curve."""
    return _curves(lambda n: np.arange(1, n + 1), curves, "future tactile step", ylabel, 5)


def metric_curves_figure(
    steps: Sequence[int], curves: Mapping[str, Sequence[float]], ylabel: str = "val pixel MSE"
):
    """Metrics over training steps (e.g. ``val/mse`` beside ``val/mse_persistence``), one line
    per named curve; a curve shorter than ``steps`` is drawn at its first steps."""
    return _curves(lambda n: list(steps)[:n], curves, "training step", ylabel, 6)


def ablation_figure(
    names: Sequence[str],
    means: Sequence[float],
    stds: Sequence[float],
    runs: Sequence[Sequence[float]],
    persistence: float,
    ylabel: str = "val pixel MSE",
):
    """Bars (mean +- std over seeds) per ablation, every seed's value as a dot (so the spread is
    visible) and the persistence baseline as a dashed line."""
    fig = _figure(1.3 * len(names) + 2, 3.2)
    ax = fig.add_subplot()
    x = np.arange(len(names))
    ax.bar(x, means, yerr=stds, capsize=4)
    for i, values in enumerate(runs):
        ax.plot([i] * len(values), values, "k.", ms=4)
    ax.axhline(persistence, color="tab:red", ls="--", label="persistence")
    ax.set_xticks(x, list(names), rotation=20)
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
