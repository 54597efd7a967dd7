"""Tactile representation on the real 9DTact frames shipped in exumi_jax/assets."""

import cv2
import numpy as np
import pytest

from exumi_jax.data import tactile


@pytest.fixture(scope="module")
def calib(sensor_dir):
    return tactile.load_calibration(sensor_dir)


@pytest.fixture(scope="module")
def ball_pair(sensor_dir):
    d = sensor_dir / "depth_calibration"
    ref = cv2.imread(str(d / "rectify_crop_ref.png"), cv2.IMREAD_GRAYSCALE)
    press = cv2.imread(str(d / "rectify_crop_sample.png"), cv2.IMREAD_GRAYSCALE)
    return ref, press


def test_rectify_crop_matches_released_crop(calib, sensor_dir):
    ours = tactile.to_gray(tactile.rectify_crop(calib.ref_raw, calib))
    released = cv2.imread(
        str(sensor_dir / "depth_calibration" / "rectify_crop_ref.png"), cv2.IMREAD_GRAYSCALE
    )
    assert ours.shape == released.shape == (345, 460)
    # the released crop is of another capture of the same no-contact scene
    diff = np.abs(ours.astype(int) - released.astype(int))
    assert diff.mean() < 1.5
    # the released crop's origin: centre (236, 327) - size / 2, truncated -> row 63, col 97
    rect = tactile.to_gray(calib.ref_raw[calib.row_index, calib.col_index]).astype(int)
    np.testing.assert_array_equal(ours, rect[63:408, 97:557])
    # one pixel off, up or down, left or right or diagonally, is clearly worse than that origin
    err = {
        (dr, dc): np.abs(rect[63 + dr : 408 + dr, 97 + dc : 557 + dc] - released).mean()
        for dr in (-1, 0, 1)
        for dc in (-1, 0, 1)
    }
    assert err[0, 0] == pytest.approx(diff.mean())
    for shift, e in err.items():
        assert shift == (0, 0) or e > err[0, 0] + 0.02, (shift, e, err[0, 0])


def test_reference_inactive_and_ball_press_active(calib, ball_pair):
    ref, press = ball_pair
    other_ref = calib.reference_gray()  # a second no-contact capture: real sensor noise
    assert tactile.active_share(other_ref, ref, threshold=10) < 0.001
    assert not tactile.is_active(other_ref, ref, pixel_threshold=10, share_threshold=0.01)
    assert tactile.active_share(press, ref, threshold=10) > 0.1
    assert tactile.is_active(press, ref, pixel_threshold=10, share_threshold=0.01)


def test_press_centre_is_in_the_imprint(ball_pair):
    ref, press = ball_pair
    centre = tactile.contact_center(press, ref, threshold=10)
    assert centre is not None
    dark = ref.astype(int) - press.astype(int)
    rows, cols = np.nonzero(dark > 20)  # the core of the imprint
    assert rows.min() < centre[0] < rows.max() and cols.min() < centre[1] < cols.max()
    # within ~1 mm of the centre of the dark core
    assert np.hypot(centre[0] - rows.mean(), centre[1] - cols.mean()) < 20
    assert tactile.contact_center(ref, ref) is None


def test_representation_channels_and_clipping(ball_pair):
    ref, press = ball_pair
    rep = tactile.representation(press, ref, scale=7.0)
    assert rep.shape == (345, 460, 3) and rep.dtype == np.uint8
    np.testing.assert_array_equal(rep[..., 0], press)
    diff = press.astype(int) - ref.astype(int)
    np.testing.assert_array_equal(rep[..., 1], np.clip(7 * np.maximum(diff, 0), 0, 255))
    np.testing.assert_array_equal(rep[..., 2], np.clip(7 * np.maximum(-diff, 0), 0, 255))
    # above 36 grey levels 7 * diff > 255 must clip, not wrap (the official pipeline wraps)
    deeper = np.clip(press.astype(int) - 30, 0, 255).astype(np.uint8)
    rep_deep = tactile.representation(deeper, ref, scale=7.0)
    very_dark = (ref.astype(int) - deeper.astype(int)) >= 37
    assert very_dark.sum() > 100
    assert np.all(rep_deep[..., 2][very_dark] == 255)
    # rim brighter than reference shows in channel 1 around, not inside, the imprint
    assert rep[..., 1].max() > 100
    assert np.all(rep[..., 1][diff < 0] == 0)


def test_representation_rejects_mismatched_shapes(ball_pair):
    ref, press = ball_pair
    with pytest.raises(ValueError, match="must be equal"):
        tactile.representation(press[:-1], ref)


def test_depth_darkening_inverse(calib):
    p2d = calib.pixel_to_depth
    k = np.arange(2, 36, dtype=float)
    np.testing.assert_allclose(
        tactile.depth_to_darkening(tactile.darkening_to_depth(k, p2d), p2d), k, atol=1e-3
    )
    assert tactile.depth_to_darkening(0.0, p2d) == 0.0
    assert tactile.depth_to_darkening(5.0, p2d) == len(p2d) - 1  # saturates


def test_combine_side_by_side_and_resize():
    left = np.zeros((7, 5, 3), np.uint8)
    right = np.full((7, 5, 3), 200, np.uint8)
    both = tactile.combine(left, right)
    assert both.shape == (7, 10, 3)
    assert both[:, :5].max() == 0 and both[:, 5:].min() == 200
    small = tactile.combine(left, right, (11, 13))
    assert small.shape == (11, 13, 3)
    assert small[:, :5].mean() < 50 and small[:, -5:].mean() > 150
    with pytest.raises(ValueError):
        tactile.combine(left, right[:, :4])


def test_missing_calibration_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="row_index.npy"):
        tactile.load_calibration(tmp_path)
