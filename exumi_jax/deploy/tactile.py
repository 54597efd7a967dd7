"""Raw 9DTact frames -> the ``tactile_combined`` representation, in numpy, with the calibration
the artifact packs (the same processing as the dataset's)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from exumi_jax.deploy.manifest import CALIBRATION, RAW_TACTILE


def bgr_to_gray(img: np.ndarray) -> np.ndarray:
    """``(..., 3)`` uint8 BGR -> ``(...)`` uint8 grey, OpenCV's fixed-point BT.601 weights
    (``cv2.COLOR_BGR2GRAY`` exactly)."""
    x = img.astype(np.int32)
    return ((x[..., 0] * 1868 + x[..., 1] * 9617 + x[..., 2] * 4899 + 8192) >> 14).astype(np.uint8)


def area_weights(src: int, dst: int) -> np.ndarray:
    """``(dst, src)`` weights of OpenCV's ``INTER_AREA`` downscaling along one axis: each output
    pixel averages the input pixels its footprint covers, partial ones by the covered share."""
    scale = src / dst
    w = np.zeros((dst, src))
    for d in range(dst):
        f1, f2 = d * scale, (d + 1) * scale
        cell = min(scale, src - f1)
        s1, s2 = int(np.ceil(f1)), min(int(np.floor(f2)), src - 1)
        if s1 - f1 > 1e-3:
            w[d, s1 - 1] = (s1 - f1) / cell
        w[d, s1:s2] = 1.0 / cell
        if f2 - s2 > 1e-3:
            w[d, s2] = min(f2 - s2, 1.0) / cell
    return w


class TactileProcessor:
    """Raw 9DTact camera frames of both pads -> the processed ``tactile_combined`` frame, as the
    dataset pipeline makes it: rectify by the remap tables, crop around the calibrated centre,
    grey, the 3-channel representation against the no-contact reference, each pad area-resized
    to ``(R, R / 2)``, left | right. ``__call__(left, right)``: ``(..., 480, 640, 3)`` uint8 BGR
    each -> ``(..., R, R, 3)`` uint8."""

    def __init__(self, root: Path, info: dict):
        self.info = info
        with np.load(root / CALIBRATION) as z:
            maps = {
                s: (z[f"{s}_row"], z[f"{s}_col"], z[f"{s}_ref_gray"]) for s in ("left", "right")
            }
        self.scale = float(info["scale"])
        self.raw_shape = tuple(info["raw_shape"])
        h, w = self.crop = tuple(info["crop_shape"])
        # rectify + crop as one gather of flat pixel indices into the raw frame
        self.index, self.ref = {}, {}
        for side, (row, col, ref) in maps.items():
            r0, c0 = info["crop_origin"][side]
            rows = row[r0 : r0 + h, c0 : c0 + w].astype(np.int64)
            self.index[side] = rows * self.raw_shape[1] + col[r0 : r0 + h, c0 : c0 + w]
            self.ref[side] = ref.astype(np.float32)
        res = int(info["resolution"])
        self.wy = area_weights(h, res).astype(np.float32)
        self.wx = area_weights(w, res // 2).astype(np.float32)

    def pad(self, raw: np.ndarray, side: str) -> np.ndarray:
        flat = raw.reshape(*raw.shape[:-3], -1, 3)
        gray = bgr_to_gray(np.take(flat, self.index[side], axis=-2)).astype(np.float32)
        diff = gray - self.ref[side]
        # the representation's channels, truncated to uint8 as the dataset stores them
        bright = np.clip(self.scale * np.maximum(diff, 0.0), 0, 255).astype(np.uint8)
        dark = np.clip(self.scale * np.maximum(-diff, 0.0), 0, 255).astype(np.uint8)
        # separable area weights: rows, then columns (two small matmuls per channel)
        small = [self.wy @ c.astype(np.float32) @ self.wx.T for c in (gray, bright, dark)]
        return np.clip(np.rint(np.stack(small, axis=-1)), 0, 255).astype(np.uint8)

    def __call__(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        for name, a in zip(RAW_TACTILE, (left, right), strict=True):
            if a.shape[-3:] != (*self.raw_shape, 3):
                raise ValueError(
                    f"{name}: raw frames are {list(a.shape)}, the calibration is for "
                    f"{list(self.raw_shape)} x 3 (BGR)"
                )
        return np.concatenate([self.pad(left, "left"), self.pad(right, "right")], axis=-2)
