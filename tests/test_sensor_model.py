"""The 9DTact renderer against the real sensor and against contact mechanics."""

import cv2
import numpy as np
import pytest

from exumi_jax.data import tactile
from exumi_jax.sim.sensor_model import SHAPES, Contact, GelParams, SensorModel


@pytest.fixture(scope="module")
def calib(sensor_dir):
    return tactile.load_calibration(sensor_dir)


@pytest.fixture(scope="module")
def small(calib):
    return SensorModel(calib, (46, 61))


def _radial(diff, mm_per_px):
    d = cv2.GaussianBlur(diff.astype(np.float32), (0, 0), 2)
    cy, cx = np.unravel_index(np.argmax(d), d.shape)
    yy, xx = np.indices(d.shape)
    rr = np.hypot(yy - cy, xx - cx) * mm_per_px
    return np.array([d[(rr >= a) & (rr < a + 0.5)].mean() for a in np.arange(0, 8, 0.5)])


def test_ball_press_matches_the_real_sensor(calib, sensor_dir):
    """A 4 mm ball (the released calibration press) rendered at full resolution."""
    d = sensor_dir / "depth_calibration"
    ref = cv2.imread(str(d / "rectify_crop_ref.png"), cv2.IMREAD_GRAYSCALE).astype(float)
    press = cv2.imread(str(d / "rectify_crop_sample.png"), cv2.IMREAD_GRAYSCALE).astype(float)
    real = _radial(ref - press, calib.mm_per_pixel)
    model = SensorModel(calib, (345, 460), gel=GelParams(noise_std=0.0, flicker_std=0.0))
    img, state = model.render(Contact("sphere", (0.0, 0.0), 1.25, 4.0), np.random.default_rng(0))
    ours = _radial(model.ref - img.astype(float), calib.mm_per_pixel)
    # darkening in the imprint and the bright rim around it, ring by ring (grey levels)
    assert np.abs(ours - real).mean() < 2.0
    assert abs(ours[0] - real[0]) < 3.0  # centre darkening ~33 grey levels
    assert ours[6:12].min() < -5 and real[6:12].min() < -5  # bright rim 3-6 mm out
    assert 0.5 < state.normal_n < 10.0  # newtons, a firm fingertip press


def test_no_contact_is_the_reference_plus_noise(small):
    img, state = small.render(None, np.random.default_rng(1))
    assert state.normal_n == 0.0 and state.center_uv == (-1.0, -1.0)
    assert tactile.active_share(img, small.reference(), 10) == 0.0
    assert np.abs(img.astype(int) - small.reference().astype(int)).mean() < 2.0


@pytest.mark.parametrize("shape", SHAPES)
def test_every_shape_presses_an_active_imprint(small, shape):
    c = Contact(
        shape,
        (1.0, -0.5),
        0.9,
        {"box_edge": 0.8, "fabric": 40.0}.get(shape, 6.0),
        compliance=0.6 if shape == "soft_ball" else 0.0,
    )
    img, state = small.render(c, np.random.default_rng(2))
    assert tactile.active_share(img, small.reference(), 10) > 0.02
    assert state.normal_n > 0
    u, v = state.center_uv
    assert 0 <= u <= 1 and 0 <= v <= 1


def test_deeper_press_darker_and_stronger(small):
    rng = np.random.default_rng(3)
    prev_dark, prev_force = -1.0, -1.0
    for pen in (0.3, 0.6, 0.9, 1.2):
        img, st = small.render(Contact("sphere", (0, 0), pen, 5.0), rng)
        dark = float((small.ref - img).max())
        assert dark > prev_dark and st.normal_n > prev_force
        prev_dark, prev_force = dark, st.normal_n


def test_contact_centre_follows_the_object(small):
    rng = np.random.default_rng(4)
    _, a = small.render(Contact("sphere", (-5.0, -3.0), 0.8, 4.0), rng)
    _, b = small.render(Contact("sphere", (5.0, 3.0), 0.8, 4.0), rng)
    assert a.center_uv[0] < 0.4 < 0.6 < b.center_uv[0]
    assert a.center_uv[1] < 0.5 < b.center_uv[1]


def test_shear_drags_the_imprint_and_slips_past_friction(calib):
    model = SensorModel(calib, (69, 92), gel=GelParams(noise_std=0.0, flicker_std=0.0))
    rng = np.random.default_rng(5)
    base = Contact("sphere", (0, 0), 1.0, 5.0)
    img0, st0 = model.render(base, rng)
    fn = st0.normal_n
    push = Contact("sphere", (0, 0), 1.0, 5.0, tangential_n=(0.5 * fn, 0.0))
    img1, st1 = model.render(push, rng)
    c0 = tactile.contact_center(img0, model.reference(), 5)
    c1 = tactile.contact_center(img1, model.reference(), 5)
    assert c1[1] > c0[1] + 0.5  # moved along +u (columns), in pixels
    assert not st1.slip and st1.shear_mm[0] > 0
    too_much = Contact("sphere", (0, 0), 1.0, 5.0, tangential_n=(0.0, -5 * fn))
    _, st2 = model.render(too_much, rng)
    assert st2.slip
    assert np.hypot(*st2.tangential_n) == pytest.approx(model.gel.friction * fn, rel=1e-6)


def test_twist_rotates_an_edge_imprint(calib):
    model = SensorModel(calib, (69, 92), gel=GelParams(noise_std=0.0, flicker_std=0.0))
    rng = np.random.default_rng(6)

    def orientation(img):
        dark = np.maximum(model.ref - img.astype(float), 0)
        yy, xx = np.indices(dark.shape)
        w = dark / dark.sum()
        my, mx = (yy * w).sum(), (xx * w).sum()
        cyy = ((yy - my) ** 2 * w).sum()
        cxx = ((xx - mx) ** 2 * w).sum()
        cxy = ((xx - mx) * (yy - my) * w).sum()
        return 0.5 * np.arctan2(2 * cxy, cxx - cyy)

    flat, _ = model.render(Contact("cylinder", (0, 0), 0.8, 6.0, angle_rad=0.0), rng)
    twisted, st = model.render(
        Contact("cylinder", (0, 0), 0.8, 6.0, angle_rad=0.0, torque_nmm=30.0), rng
    )
    assert st.twist_rad > 0
    assert orientation(twisted) - orientation(flat) > 0.02


def test_fabric_weave_is_visible(calib):
    model = SensorModel(calib, (173, 230), gel=GelParams(noise_std=0.0, flicker_std=0.0))
    rng = np.random.default_rng(7)
    smooth, _ = model.render(Contact("sphere", (0, 0), 0.5, 40.0), rng)
    weave, _ = model.render(Contact("fabric", (0, 0), 0.7, 40.0, texture_period_mm=1.6), rng)
    core = (slice(60, 110), slice(80, 150))

    def texture(img):  # high-passed change from the reference: the weave, not the curvature
        change = (model.ref - img.astype(np.float32)).astype(np.float32)
        return (change - cv2.GaussianBlur(change, (0, 0), 10))[core].std()

    assert texture(weave) > 2 * texture(smooth)


def test_mirrored_sensor_reference(calib):
    left = SensorModel(calib, (20, 27))
    right = SensorModel(calib, (20, 27), mirror=True)
    np.testing.assert_array_equal(left.reference()[:, ::-1], right.reference())


def test_a_solve_is_reused_only_for_the_same_contact_and_a_contact_cannot_change(calib):
    import dataclasses

    model = SensorModel(calib, (46, 61))
    fresh = SensorModel(calib, (46, 61))
    c = Contact("sphere", np.array([1.0, -0.5]), 0.8, 4.0, tangential_n=np.array([0.3, 0.0]))
    assert c.center_mm == (1.0, -0.5) and type(c.tangential_n[0]) is float
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.penetration_mm = 1.5
    depth, state = model.solve(c)
    again, _ = model.solve(c)
    assert again is depth  # the render's solve of the pad reader's contact
    # an equal but new contact and a changed one are solved afresh, as a new model would
    for other in (dataclasses.replace(c), dataclasses.replace(c, penetration_mm=1.2)):
        got, st = model.solve(other)
        want, wst = fresh.solve(other)
        assert got is not depth and np.array_equal(got, want) and st == wst
    assert model.solve(dataclasses.replace(c, penetration_mm=1.2))[1].normal_n > state.normal_n
