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


# ---------------------------------------------------------------- against scipy (the reference)
BATCHES = [(), (1,), (257,), (4, 3, 5)]


def _rotvecs(shape, seed):
    """Rotation vectors of ``shape + (3,)``: generic angles, angles near 0 on both sides of the
    Taylor threshold, near pi, above pi, and exactly 0 and pi."""
    rng = np.random.default_rng(seed)
    n = int(np.prod(shape))
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    pool = np.concatenate(
        [
            rng.uniform(0.0, np.pi, 64),
            10.0 ** rng.uniform(-12, -1, 64),
            np.pi - 10.0 ** rng.uniform(-12, -1, 64),
            rng.uniform(np.pi, 2 * np.pi, 32),
            [0.0, np.pi, 1e-3, np.pi - 1e-3],
        ]
    )
    angle = pool[
        rng.permutation(len(pool))[:n] if n <= len(pool) else rng.integers(0, len(pool), n)
    ]
    if n > 8:
        angle[:4] = [0.0, np.pi, 1e-3, np.pi - 1e-3]
    return (axis * angle[:, None]).reshape(*shape, 3)


def _scipy(fn, x, inner, outer):
    """Apply a scipy Rotation conversion to a flattened batch and restore the batch shape."""
    batch = x.shape[: x.ndim - len(inner)]
    return np.asarray(fn(x.reshape(-1, *inner))).reshape(*batch, *outer)


@pytest.mark.parametrize("shape", BATCHES)
def test_rotvec_quat_matrix_conversions_match_scipy(shape):
    rv = _rotvecs(shape, seed=len(shape) + sum(shape))
    rng = np.random.default_rng(11)
    tight = dict(atol=1e-12, rtol=0)

    ref_q = _scipy(lambda r: Rotation.from_rotvec(r).as_quat(), rv, (3,), (4,))
    np.testing.assert_allclose(g.rotvec_to_quat(rv), ref_q, **tight)
    ref_m = _scipy(lambda r: Rotation.from_rotvec(r).as_matrix(), rv, (3,), (3, 3))
    np.testing.assert_allclose(g.rotvec_to_mat(rv), ref_m, **tight)

    # quaternions of any norm and sign, and the w = 0 sign conventions
    q = ref_q * rng.uniform(0.3, 3.0, size=shape + (1,)) * rng.choice([-1.0, 1.0], shape + (1,))
    pos = rng.normal(size=shape + (3,))
    np.testing.assert_allclose(g.pose_to_mat(pos, q), g.pose_mats(pos, rv), **tight)
    if q.ndim == 2 and len(q) > 8:
        q[:4] = [[-1.0, 0, 0, 0], [0, -2.0, 0, 0], [0, 0, -0.5, 0], [0.6, -0.8, 0, 0]]
    np.testing.assert_allclose(
        g.quat_to_mat(q),
        _scipy(lambda x: Rotation.from_quat(x).as_matrix(), q, (4,), (3, 3)),
        **tight,
    )
    np.testing.assert_allclose(
        g.quat_to_rotvec(q),
        _scipy(lambda x: Rotation.from_quat(x).as_rotvec(), q, (4,), (3,)),
        **tight,
    )

    ref_canon = _scipy(
        lambda m: Rotation.from_matrix(m).as_quat(canonical=True), ref_m, (3, 3), (4,)
    )
    np.testing.assert_allclose(g.mat_to_quat(ref_m), ref_canon, **tight)

    want = np.zeros(shape + (4, 4))
    want[..., :3, :3], want[..., :3, 3], want[..., 3, 3] = ref_m, pos, 1.0
    np.testing.assert_allclose(g.pose_mats(pos, rv), want, **tight)


def test_mat_to_quat_of_non_orthogonal_and_half_turn_matrices_matches_scipy():
    rng = np.random.default_rng(12)
    mats = Rotation.random(300, random_state=13).as_matrix()
    # half turns about random axes: the trace is -1, one of the diagonal branches is needed
    axes = rng.normal(size=(100, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    half = Rotation.from_rotvec(axes * (np.pi - 10.0 ** rng.uniform(-14, -6, (100, 1)))).as_matrix()
    for m in (mats, half, mats + rng.normal(scale=1e-6, size=mats.shape), 1.3 * mats):
        np.testing.assert_allclose(
            g.mat_to_quat(m), Rotation.from_matrix(m).as_quat(canonical=True), atol=1e-12, rtol=0
        )
    with pytest.raises(ValueError, match="determinant"):
        g.mat_to_quat(-mats[:3])
    with pytest.raises(ValueError, match="zero norm"):
        g.quat_to_mat(np.zeros(4))


def test_slerp_matches_scipy_including_near_half_turn_segments():
    from scipy.spatial.transform import Slerp

    rng = np.random.default_rng(14)
    for trial in range(10):
        n = int(rng.integers(2, 9))
        times = np.cumsum(rng.uniform(0.01, 0.3, size=n))
        keys = Rotation.random(n, random_state=trial).as_quat() * rng.choice([-1.0, 1.0], (n, 1))
        if trial % 2:  # a segment of almost a half turn
            keys[1] = (
                Rotation.from_quat(keys[0]) * Rotation.from_rotvec([0, 0, np.pi - 1e-6])
            ).as_quat()
        query = np.concatenate([times, rng.uniform(times[0], times[-1], 40)])
        rng.shuffle(query)
        _, q = g.interpolate_poses(times, rng.normal(size=(n, 3)), keys, query)
        want = g.quat_continuity(Slerp(times, Rotation.from_quat(keys))(query).as_quat())
        np.testing.assert_allclose(q, want, atol=1e-12, rtol=0)


def test_rot6d_to_mat_degenerate_identity_mode():
    d6 = g.mat_to_rot6d(Rotation.random(6, random_state=15).as_matrix()) * 2.0
    d6[1] = 0.0  # both rows zero
    d6[3, 3:] = 3.0 * d6[3, :3]  # parallel rows
    d6[4, :3] = 1e-7  # first row below eps=1e-6, above the default eps
    out = g.rot6d_to_mat(d6, degenerate="identity", eps=1e-6)
    np.testing.assert_array_equal(out[[1, 3, 4]], np.broadcast_to(np.eye(3), (3, 3, 3)))
    good = [0, 2, 5]
    np.testing.assert_allclose(out[good], g.rot6d_to_mat(d6[good]), atol=0, rtol=0)
    with pytest.raises(ValueError, match="degenerate"):
        g.rot6d_to_mat(d6[[0, 3]])
    assert np.isfinite(g.rot6d_to_mat(d6[4])).all()  # 1e-7 is fine for the default eps


def test_pose_helpers_batch_rules():
    rng = np.random.default_rng(16)
    pos, rv = rng.normal(size=(2, 5, 3)), _rotvecs((2, 5), seed=17)
    mats = g.pose_mats(pos, rv)
    assert mats.shape == (2, 5, 4, 4)
    np.testing.assert_array_equal(mats[1, 2], g.pose_mats(pos[1, 2], rv[1, 2]))
    with pytest.raises(ValueError, match="batch"):
        g.pose_mats(pos, rv[:, 0])  # no broadcasting of one rotation over a trajectory
    with pytest.raises(ValueError, match="batch"):
        g.pos_rotmat_to_mat(pos[0], g.rotvec_to_mat(rv))
    # the reference of relative_pose broadcasts: each trajectory relative to its last frame
    rel = g.relative_pose(mats[:, -1:], mats)
    for b in range(2):
        np.testing.assert_allclose(rel[b], g.relative_pose(mats[b, -1], mats[b]), atol=1e-15)
    np.testing.assert_allclose(rel[:, -1], np.broadcast_to(np.eye(4), (2, 4, 4)), atol=1e-12)


def test_geometry_imports_only_numpy_and_the_stdlib():
    """The deploy runtime imports this module: it must stay free of scipy and of the package."""
    import ast
    import sys
    from pathlib import Path

    path = Path(g.__file__)
    roots = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            roots |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, "geometry imports nothing of the package"
            roots.add(node.module.split(".")[0])
    assert roots - sys.stdlib_module_names == {"numpy"}
