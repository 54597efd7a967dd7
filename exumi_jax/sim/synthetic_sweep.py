"""Synthetic ArUco sweep videos with a known AR-to-camera latency (latency fixture).

``render_sweep`` writes a latency-calibration video: a printed ArUco marker seen by the
gripper camera while the gripper sweeps side to side, and the AR poses of that motion stamped
on the board clock ``latency`` seconds late, with pose noise, jittered packet times and frames
where the marker is occluded (dropped detections). The true latency is returned with the poses.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from exumi_jax.data.raw.video_meta import set_mp4_creation_time

__all__ = [
    "ArucoSweepConfig",
    "SweepTruth",
    "sweep_motion",
    "render_sweep",
    "render_sweep_video",
    "board_times",
]


@dataclass
class ArucoSweepConfig:
    """Sweep video and AR stream. Times in s, sizes in px, motion in m."""

    seconds: float = 30.0
    fps: float = 30.0
    width: int = 640
    height: int = 360
    latency: float = 0.0873  # board stamps the AR pose this late (s)
    start: int = 1_765_000_000  # video start, unix s (the MP4 header has 1 s resolution)
    marker_id: int = 4
    marker_px: int = 72
    px_per_m: float = 1400.0  # image shift per metre of sideways gripper motion
    pose_hz: float = 72.0
    pose_noise: float = 0.001  # m, AR position noise
    packet_jitter: float = 0.002  # s, std of the receipt-time jitter
    occluded_share: float = 0.05  # frames with the marker hidden
    seed: int = 0


@dataclass
class SweepTruth:
    latency: float
    pose_time: np.ndarray  # (N,) board clock s
    pose: np.ndarray  # (N, 7) xyz + xyzw, AR world frame
    frame_times: np.ndarray  # (F,) camera clock s
    occluded: np.ndarray  # (F,) bool


def sweep_motion(cfg: ArucoSweepConfig) -> Callable[[np.ndarray], np.ndarray]:
    """``x(t)`` (m) of the gripper on the camera clock: a few incommensurate sines, so no
    shift of the signal looks like another (no periodic ambiguity)."""
    rng = np.random.default_rng(cfg.seed)
    freqs = rng.uniform(0.25, 1.1, 3)
    amps = np.array([0.06, 0.035, 0.02])
    phases = rng.uniform(0, 2 * np.pi, 3)
    t0 = float(cfg.start)

    def x(t: np.ndarray) -> np.ndarray:
        tt = np.asarray(t, np.float64)[..., None] - t0
        return np.sum(amps * np.sin(2 * np.pi * freqs * tt + phases), axis=-1)

    return x


def render_sweep_video(
    path: str | os.PathLike, cfg: ArucoSweepConfig, x_of: Callable[[np.ndarray], np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Write the sweep video (creation time ``cfg.start``); ``x_of(t)`` is the gripper's
    sideways position (m) at camera time t. Returns ``(frame_times, occluded)``."""
    rng = np.random.default_rng(cfg.seed + 1)
    n_frames = int(round(cfg.seconds * cfg.fps))
    frame_times = cfg.start + np.arange(n_frames) / cfg.fps
    occluded = rng.random(n_frames) < cfg.occluded_share
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    m = cv2.aruco.generateImageMarker(d, cfg.marker_id, cfg.marker_px)
    pad = cfg.marker_px // 4  # white quiet zone around the marker, as printed
    sprite = np.full((cfg.marker_px + 2 * pad,) * 2, 255, np.uint8)
    sprite[pad:-pad, pad:-pad] = m
    texture = rng.normal(150, 12, (cfg.height, cfg.width)).astype(np.float32)
    texture = cv2.GaussianBlur(texture, (0, 0), 4)
    writer = cv2.VideoWriter(
        str(path), cv2.VideoWriter_fourcc(*"mp4v"), cfg.fps, (cfg.width, cfg.height)
    )
    if not writer.isOpened():
        raise RuntimeError(f"{path}: cannot open a video writer")
    xs = x_of(frame_times)
    s = sprite.shape[0]
    for i in range(n_frames):
        img = texture.copy()
        if not occluded[i]:
            # moving the gripper right moves the marker left in the image
            cx = cfg.width / 2 - cfg.px_per_m * xs[i]
            cy = cfg.height / 2 + 8 * np.sin(0.7 * i / cfg.fps)
            a = np.array([[1, 0, cx - s / 2], [0, 1, cy - s / 2]], np.float64)
            warped = cv2.warpAffine(sprite.astype(np.float32), a, (cfg.width, cfg.height))
            mask = cv2.warpAffine(np.ones_like(sprite, np.float32), a, (cfg.width, cfg.height))
            img = img * (1 - mask) + warped
        frame = np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
        writer.write(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
    writer.release()
    set_mp4_creation_time(path, cfg.start)
    return frame_times, occluded


def board_times(
    t0: float, t1: float, hz: float, jitter: float, rng: np.random.Generator
) -> np.ndarray:
    """Receipt times on the board clock: a regular rate with jitter, strictly increasing."""
    n = int((t1 - t0) * hz)
    t = t0 + np.arange(n) / hz + rng.normal(0, jitter, n)
    t.sort()
    keep = np.concatenate([[True], np.diff(t) > 1e-6])
    return t[keep]


def render_sweep(path: str | os.PathLike, cfg: ArucoSweepConfig | None = None) -> SweepTruth:
    """Write the sweep video at ``path`` and return its AR stream (board clock) with the truth."""
    cfg = cfg or ArucoSweepConfig()
    rng = np.random.default_rng(cfg.seed + 2)
    x_of = sweep_motion(cfg)
    frame_times, occluded = render_sweep_video(path, cfg, x_of)
    # AR stream: sampled on the board clock from 2 s before to 2 s after the video
    tb = board_times(
        cfg.start - 2, cfg.start + cfg.seconds + 2, cfg.pose_hz, cfg.packet_jitter, rng
    )
    t_event = tb - cfg.latency  # what the board stamps at tb happened at tb - latency
    pos = np.stack([x_of(t_event), 0.01 * np.sin(t_event - cfg.start), np.full(len(tb), 1.2)], -1)
    pos = pos + rng.normal(0, cfg.pose_noise, pos.shape)
    pose = np.concatenate([pos, np.tile([0.0, 0.0, 0.0, 1.0], (len(tb), 1))], 1)
    return SweepTruth(cfg.latency, tb, pose, frame_times, occluded)
