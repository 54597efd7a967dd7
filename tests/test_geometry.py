import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from exumi_jax import geometry as g


def _random_quats(n, seed=0):
    return Rotation.random(n, random_state=seed).as_quat()


def test_rotvec_quat_round_trip():
    rv = Rotation.random(7, random_state=1).as_rotvec()
    back = g.quat_to_rotvec(g.rotvec_to_quat(rv))
    np.testing.assert_allclose(back, rv, atol=1e-10)


def test_pose_mat_round_trip_and_batch_shapes():
    pos = np.random.default_rng(0).normal(size=(5, 3, 3))
    quat = _random_quats(15).reshape(5, 3, 4)
    mat = g.pose_to_mat(pos, quat)
    assert mat.shape == (5, 3, 4, 4)
    p2, q2 = g.mat_to_pose(mat)
    np.testing.assert_allclose(p2, pos, atol=1e-12)
    # same rotation up to sign
    dots = np.abs(np.sum(q2 * quat, axis=-1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-10)


def test_rot6d_uses_first_two_rows_and_round_trips():
    mats = g.quat_to_mat(_random_quats(11, seed=2))
    d6 = g.mat_to_rot6d(mats)
    assert d6.shape == (11, 6)
    np.testing.assert_allclose(d6[:, :3], mats[:, 0, :])
    np.testing.assert_allclose(d6[:, 3:], mats[:, 1, :])
    np.testing.assert_allclose(g.rot6d_to_mat(d6), mats, atol=1e-12)
    # Gram-Schmidt repairs a perturbed prediction into a proper rotation
    noisy = g.rot6d_to_mat(d6 * 1.7 + 0.01)
    np.testing.assert_allclose(
        noisy @ np.swapaxes(noisy, -1, -2), np.broadcast_to(np.eye(3), (11, 3, 3)), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(noisy), 1.0, atol=1e-12)
    with pytest.raises(ValueError, match="degenerate"):
        g.rot6d_to_mat(np.array([1.0, 0, 0, 2.0, 0, 0]))


def test_relative_pose_identity_and_composition():
    rng = np.random.default_rng(3)
    a = g.pose_to_mat(rng.normal(size=3), _random_quats(1, 4)[0])
    b = g.pose_to_mat(rng.normal(size=3), _random_quats(1, 5)[0])
    np.testing.assert_allclose(g.relative_pose(a, a), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(a @ g.relative_pose(a, b), b, atol=1e-12)
    np.testing.assert_allclose(g.invert_pose_mat(a), np.linalg.inv(a), atol=1e-12)


def test_quat_continuity_across_sign_flip():
    rots = Rotation.from_euler("z", np.linspace(0, 3.0, 13)[:, None])
    q = rots.as_quat()
    q[5:] *= -1  # same rotations, a flip in the middle
    q[9:] *= -1  # and a second flip back
    fixed = g.quat_continuity(q)
    assert np.all(np.sum(fixed[1:] * fixed[:-1], axis=1) > 0)
    # still the same rotations
    np.testing.assert_allclose(np.abs(np.sum(fixed * q, axis=1)), 1.0, atol=1e-12)


def test_slerp_midpoint_and_linear_position():
    times = np.array([0.0, 1.0])
    pos = np.array([[0.0, 0, 0], [2.0, -4.0, 1.0]])
    q0 = Rotation.identity().as_quat()
    q1 = Rotation.from_rotvec([0, 0, np.pi / 2]).as_quat()
    # give the second key the "wrong" sign: slerp must still take the short way
    quat = np.stack([q0, -q1])
    p, q = g.interpolate_poses(times, pos, quat, np.array([0.5, 0.25]))
    np.testing.assert_allclose(p[0], [1.0, -2.0, 0.5])
    np.testing.assert_allclose(p[1], [0.5, -1.0, 0.25])
    mid = Rotation.from_quat(q[0])
    assert np.isclose(mid.magnitude(), np.pi / 4)
    np.testing.assert_allclose(mid.as_rotvec(), [0, 0, np.pi / 4], atol=1e-12)
    np.testing.assert_allclose(Rotation.from_quat(q[1]).as_rotvec(), [0, 0, np.pi / 8], atol=1e-12)


def test_interpolate_matches_keys_and_rejects_bad_times():
    rng = np.random.default_rng(7)
    times = np.cumsum(rng.uniform(0.01, 0.05, size=9))
    pos = rng.normal(size=(9, 3))
    quat = _random_quats(9, 8)
    p, q = g.interpolate_poses(times, pos, quat, times)
    np.testing.assert_allclose(p, pos, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(q * quat, axis=1)), 1.0, atol=1e-9)
    with pytest.raises(ValueError, match="outside"):
        g.interpolate_poses(times, pos, quat, np.array([times[-1] + 1.0]))
    pc, _ = g.interpolate_poses(times, pos, quat, np.array([times[-1] + 1.0]), extrapolate="clamp")
    np.testing.assert_allclose(pc[0], pos[-1])
    bad = times.copy()
    bad[4] = bad[3]
    with pytest.raises(ValueError, match=r"strictly increasing: times\[3\]"):
        g.interpolate_poses(bad, pos, quat, times[:2])
    with pytest.raises(ValueError, match="NaN"):
        g.interpolate_poses(times, pos, np.full((9, 4), np.nan), times[:2])
