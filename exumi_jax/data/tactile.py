"""9DTact tactile frames: calibration, rectify + crop, 3-channel representation, activity.

A 9DTact sensor is a camera looking at an illuminated gel. Pressing an object darkens the gel
where it is indented (the darkening maps to depth through ``Pixel_to_Depth.npy``) and the
displaced gel bulges into a brighter rim around the contact. With ``g`` the calibrated grey
frame and ``r`` the no-contact reference (docs/design.md)::

    ch0 = g
    ch1 = clip(scale * max(g - r, 0), 0, 255)   # brighter: convex bulge
    ch2 = clip(scale * max(r - g, 0), 0, 255)   # darker: concave press

Images are uint8, ``(H, W)`` grey or ``(H, W, 3)`` BGR as OpenCV reads them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "CROP_SHAPE",
    "TactileCalibration",
    "load_calibration",
    "to_gray",
    "rectify_crop",
    "representation",
    "active_share",
    "is_active",
    "darkening_to_depth",
    "depth_to_darkening",
    "darkening_table",
    "contact_center",
    "combine",
]

CROP_SHAPE = (345, 460)  # rows, cols of the calibrated 9DTact image


@dataclass
class TactileCalibration:
    """One sensor's calibration (the 9DTact release layout).

    Attributes:
      row_index, col_index: ``(480, 640)`` int remap tables, ``rect = raw[row_index, col_index]``.
      center: crop centre ``(row, col)`` in the rectified frame, px.
      mm_per_pixel: scale of the calibrated image, mm / px.
      pixel_to_depth: ``(K,)`` indentation depth (mm) for a grey-level darkening of ``0..K-1``.
      ref_raw: ``(480, 640, 3)`` uint8 BGR raw no-contact frame, or None.
      crop_shape: ``(rows, cols)`` of the calibrated image.
    """

    row_index: np.ndarray
    col_index: np.ndarray
    center: tuple[int, int]
    mm_per_pixel: float
    pixel_to_depth: np.ndarray
    ref_raw: np.ndarray | None = None
    crop_shape: tuple[int, int] = CROP_SHAPE
    source: str = ""

    def reference_gray(self) -> np.ndarray:
        """The calibrated (rectified, cropped) grey no-contact frame ``(345, 460)`` uint8."""
        if self.ref_raw is None:
            raise ValueError(f"calibration {self.source!r} has no reference frame")
        return to_gray(rectify_crop(self.ref_raw, self))

    def to_attrs(self) -> dict:
        """JSON-able summary for dataset attributes (the maps themselves stay in their files)."""
        return {
            "source": self.source,
            "center": list(self.center),
            "mm_per_pixel": float(self.mm_per_pixel),
            "crop_shape": list(self.crop_shape),
            "pixel_to_depth": [float(x) for x in self.pixel_to_depth],
        }


def _need(path: Path) -> Path:
    if not path.exists():
        raise FileNotFoundError(f"9DTact calibration file missing: {path}")
    return path


def load_calibration(sensor_dir: str | os.PathLike) -> TactileCalibration:
    """Load ``camera_calibration/`` and ``depth_calibration/`` of one sensor directory."""
    root = Path(sensor_dir)
    cam, dep = root / "camera_calibration", root / "depth_calibration"
    row = np.load(_need(cam / "row_index.npy"))
    col = np.load(_need(cam / "col_index.npy"))
    if row.shape != col.shape or row.ndim != 2:
        raise ValueError(
            f"{cam}: row_index {row.shape} and col_index {col.shape} must be equal 2-D maps"
        )
    ps = np.load(_need(cam / "position_scale.npy"))
    if ps.shape != (3,):
        raise ValueError(
            f"{cam / 'position_scale.npy'}: expected [row, col, mm_per_px], got {ps.shape}"
        )
    p2d = np.load(_need(dep / "Pixel_to_Depth.npy")).astype(np.float64)
    if p2d.ndim != 1 or np.any(np.diff(p2d) < 0):
        raise ValueError(f"{dep / 'Pixel_to_Depth.npy'}: expected a non-decreasing 1-D table")
    ref_path = cam / "ref.png"
    ref = cv2.imread(str(ref_path)) if ref_path.exists() else None
    if ref is not None and ref.shape[:2] != row.shape:
        raise ValueError(f"{ref_path}: frame {ref.shape[:2]} does not match the maps {row.shape}")
    return TactileCalibration(
        row_index=row,
        col_index=col,
        center=(int(ps[0]), int(ps[1])),
        mm_per_pixel=float(ps[2]),
        pixel_to_depth=p2d,
        ref_raw=ref,
        source=str(root),
    )


def to_gray(img: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` BGR or ``(H, W)`` grey uint8 -> ``(H, W)`` grey uint8."""
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    raise ValueError(f"expected a grey (H, W) or BGR (H, W, 3) image, got {img.shape}")


def rectify_crop(raw: np.ndarray, calib: TactileCalibration) -> np.ndarray:
    """Undistort a raw frame with the remap tables and crop around the calibrated centre.

    The crop origin is ``int(centre - size / 2)``, as the 9DTact code computes it (this matches
    the released ``rectify_crop_ref.png``).
    """
    if raw.shape[:2] != calib.row_index.shape:
        raise ValueError(
            f"raw frame {raw.shape[:2]} does not match the calibration maps {calib.row_index.shape} "
            f"({calib.source})"
        )
    rect = raw[calib.row_index, calib.col_index]
    h, w = calib.crop_shape
    r0, c0 = int(calib.center[0] - h / 2), int(calib.center[1] - w / 2)
    if r0 < 0 or c0 < 0 or r0 + h > rect.shape[0] or c0 + w > rect.shape[1]:
        raise ValueError(
            f"crop {calib.crop_shape} at centre {calib.center} leaves the frame {rect.shape[:2]}"
        )
    return rect[r0 : r0 + h, c0 : c0 + w]


def _check_pair(gray: np.ndarray, ref_gray: np.ndarray) -> None:
    if gray.ndim != 2 or gray.shape != ref_gray.shape:
        raise ValueError(
            f"grey frame {gray.shape} and reference {ref_gray.shape} must be equal (H, W)"
        )


def representation(gray: np.ndarray, ref_gray: np.ndarray, scale: float = 7.0) -> np.ndarray:
    """The 3-channel tactile image ``(H, W, 3)`` uint8 ``[grey, brighter, darker]``.

    Differences are clipped to [0, 255] before the cast (the official pipeline wraps around).
    """
    _check_pair(gray, ref_gray)
    diff = gray.astype(np.float32) - ref_gray.astype(np.float32)
    out = np.empty(gray.shape + (3,), np.uint8)
    out[..., 0] = gray
    out[..., 1] = np.clip(scale * np.maximum(diff, 0.0), 0, 255)
    out[..., 2] = np.clip(scale * np.maximum(-diff, 0.0), 0, 255)
    return out


def active_share(gray: np.ndarray, ref_gray: np.ndarray, threshold: float) -> float:
    """Share of pixels with ``|gray - ref| > threshold`` (grey levels), in [0, 1]."""
    _check_pair(gray, ref_gray)
    diff = np.abs(gray.astype(np.int16) - ref_gray.astype(np.int16))
    return float(np.mean(diff > threshold))


def is_active(
    gray: np.ndarray,
    ref_gray: np.ndarray,
    pixel_threshold: float = 10.0,
    share_threshold: float = 0.01,
) -> bool:
    """A frame is active when its :func:`active_share` exceeds ``share_threshold``."""
    return active_share(gray, ref_gray, pixel_threshold) > share_threshold


def darkening_to_depth(darkening: np.ndarray, pixel_to_depth: np.ndarray) -> np.ndarray:
    """Grey-level darkening ``r - g`` -> indentation depth, mm (9DTact's lookup, interpolated).

    Darkening at or below zero is no indentation; beyond the table it saturates.
    """
    k = np.arange(len(pixel_to_depth), dtype=np.float64)
    depth = np.interp(np.asarray(darkening, np.float64), k, pixel_to_depth)
    return np.where(np.asarray(darkening) <= 0, 0.0, depth)


def depth_to_darkening(depth_mm: np.ndarray, pixel_to_depth: np.ndarray) -> np.ndarray:
    """Inverse of :func:`darkening_to_depth`: depth (mm) -> darkening (grey levels, float).

    Depths up to the table's first entry (the sensor's noise floor) give no darkening; beyond
    the last entry it saturates at ``K - 1`` grey levels, as the real sensor does.
    """
    xp, fp = darkening_table(pixel_to_depth)
    return np.interp(np.asarray(depth_mm, dtype=np.float64), xp, fp, left=0.0)


def darkening_table(pixel_to_depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(depths (K,) mm, darkenings (K,) grey levels)``: the lookup of
    :func:`depth_to_darkening`, for a caller that applies it to many frames."""
    p2d = np.asarray(pixel_to_depth, np.float64)
    # strictly increasing abscissa for interp (the real table has near-equal neighbours)
    xp = np.maximum.accumulate(p2d + np.arange(len(p2d)) * 1e-9)
    return xp, np.arange(len(p2d), dtype=np.float64)


def contact_center(
    gray: np.ndarray, ref_gray: np.ndarray, threshold: float = 10.0
) -> tuple[float, float] | None:
    """Darkening-weighted centroid ``(row, col)`` px of the pressed region, or None if no press."""
    _check_pair(gray, ref_gray)
    dark = ref_gray.astype(np.float32) - gray.astype(np.float32)
    w = np.where(dark > threshold, dark, 0.0)
    total = float(w.sum())
    if total <= 0:
        return None
    rows, cols = np.indices(w.shape)
    return float((rows * w).sum() / total), float((cols * w).sum() / total)


def combine(
    left: np.ndarray, right: np.ndarray, out_shape: tuple[int, int] | None = None
) -> np.ndarray:
    """Left and right sensor images side by side ``(H, 2W, C)``, optionally resized to
    ``out_shape = (rows, cols)`` (INTER_AREA: the tactile images are downsampled)."""
    if left.shape != right.shape:
        raise ValueError(
            f"left {left.shape} and right {right.shape} tactile images differ in shape"
        )
    both = np.concatenate([left, right], axis=1)
    if out_shape is not None and tuple(out_shape) != both.shape[:2]:
        both = cv2.resize(
            both, (int(out_shape[1]), int(out_shape[0])), interpolation=cv2.INTER_AREA
        )
    return both
