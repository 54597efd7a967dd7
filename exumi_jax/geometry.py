"""SE(3) helpers on numpy only.

Conventions (fixed by docs/design.md):
- positions in metres, angles in radians, times in seconds;
- quaternions are ``[qx, qy, qz, qw]`` (scipy's scalar-last order), unit norm; ``q`` and ``-q``
  are the same rotation;
- a rotation vector (axis-angle) is the unit axis times the angle, ``(..., 3)`` rad;
- a pose is ``(pos (..., 3), quat (..., 4))``, ``(pos (..., 3), rotvec (..., 3))`` (the dataset's
  and the robot's encoding) or a homogeneous matrix ``(..., 4, 4)``;
- rot6d follows UMI: the first two *rows* of the rotation matrix, flattened ``(..., 6)``.

Every function takes any leading batch shape ``...``; where two arrays describe the same poses
their batch shapes must be equal (no broadcasting), except in :func:`relative_pose`, whose
reference broadcasts. The rotation formulas are those of ``scipy.spatial.transform.Rotation``
(the tests compare against it) written in numpy, because the robot computer's runtime
(``exumi_jax.deploy``) imports this module and nothing but jax and numpy.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "quat_to_mat",
    "mat_to_quat",
    "rotvec_to_quat",
    "quat_to_rotvec",
    "rotvec_to_mat",
    "pose_to_mat",
    "pose_mats",
    "pos_rotmat_to_mat",
    "mat_to_pose",
    "invert_pose_mat",
    "relative_pose",
    "mat_to_rot6d",
    "rot6d_to_mat",
    "quat_continuity",
    "interpolate_poses",
    "pose_to_pos_rotvec",
]

# Below this angle (rad) the rotvec <-> quaternion scales use their Taylor series: sin(a/2)/a
# and a/sin(a/2) lose relative precision as a -> 0 and are 0/0 at 0. scipy's threshold.
_SMALL_ANGLE = 1e-3
_IDENTITY_ROT6D = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])


def _unit_quat(quat: np.ndarray) -> np.ndarray:
    """Checked ``(..., 4)`` float64 quaternions, normalized."""
    quat = np.asarray(quat, dtype=np.float64)
    if quat.ndim == 0 or quat.shape[-1] != 4:
        raise ValueError(f"quaternion must have a last axis of 4 (xyzw), got shape {quat.shape}")
    if not np.all(np.isfinite(quat)):
        raise ValueError("quaternion contains NaN or inf")
    norm = np.linalg.norm(quat, axis=-1, keepdims=True)
    if np.any(norm == 0):
        raise ValueError("quaternion of zero norm (no rotation)")
    return quat / norm


def _canonical(quat: np.ndarray) -> np.ndarray:
    """The sign of ``q`` / ``-q`` with ``qw > 0``; at ``qw == 0`` the first non-zero of
    ``qx, qy, qz`` positive (scipy's ``canonical=True``), so the choice is unique."""
    x, y, z, w = np.moveaxis(quat, -1, 0)
    flip = (w < 0) | ((w == 0) & ((x < 0) | ((x == 0) & ((y < 0) | ((y == 0) & (z < 0))))))
    return np.where(flip[..., None], -quat, quat)


def _quat_compose(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p * q`` ``(..., 4)`` xyzw (the rotation ``q`` then ``p``), normalized
    so that rounding does not accumulate along a chain of products."""
    cross = np.cross(p[..., :3], q[..., :3])
    xyz = p[..., 3:] * q[..., :3] + q[..., 3:] * p[..., :3] + cross
    w = p[..., 3] * q[..., 3] - np.sum(p[..., :3] * q[..., :3], axis=-1)
    out = np.concatenate([xyz, w[..., None]], axis=-1)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    """Quaternion(s) ``(..., 4)`` xyzw -> rotation matrices ``(..., 3, 3)``.

    The quaternion is normalized first; raises on NaN / inf or a zero quaternion."""
    q = _unit_quat(quat)
    x, y, z, w = np.moveaxis(q, -1, 0)
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    rows = [
        [x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)],
        [2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)],
        [2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def mat_to_quat(mat: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` xyzw (qw >= 0).

    A matrix that is not orthogonal to 1e-12 is replaced by its nearest rotation (the polar
    factor ``U V^T`` of its SVD) first, so the result does not depend on which of its entries
    the conversion reads. Raises on NaN / inf and on a non-positive determinant (a reflection
    or a degenerate frame: no rotation is near it).
    """
    mat = np.asarray(mat, dtype=np.float64)
    if mat.ndim < 2 or mat.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrices must be (..., 3, 3), got shape {mat.shape}")
    if not np.all(np.isfinite(mat)):
        raise ValueError("rotation matrix contains NaN or inf")
    batch = mat.shape[:-2]
    m = mat.reshape(-1, 3, 3)
    det = np.linalg.det(m)
    if np.any(det <= 0):
        i = int(np.nonzero(det <= 0)[0][0])
        raise ValueError(
            f"non-positive determinant {det[i]!r} (left-handed or degenerate frame) in "
            f"rotation matrix {i}"
        )
    gram = m @ np.swapaxes(m, -1, -2)
    ortho = np.all(np.isclose(gram, np.eye(3), atol=1e-12), axis=(-2, -1))
    if not np.all(ortho):
        u, _, vt = np.linalg.svd(m[~ortho])
        m = m.copy()
        m[~ortho] = u @ vt
    # Shepperd / Markley: four unnormalized candidates, each a multiple of the quaternion
    # (4 q_k^2 on component k, off-diagonal sums and differences elsewhere). The one chosen by
    # the largest of the diagonal entries and the trace has its largest component >= 1, so
    # normalizing it loses no precision; the others can vanish (near a half turn, 1 + tr ~ 0).
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cands = np.stack(
        [
            [
                1 - tr + 2 * m[:, 0, 0],
                m[:, 1, 0] + m[:, 0, 1],
                m[:, 2, 0] + m[:, 0, 2],
                m[:, 2, 1] - m[:, 1, 2],
            ],
            [
                m[:, 1, 0] + m[:, 0, 1],
                1 - tr + 2 * m[:, 1, 1],
                m[:, 2, 1] + m[:, 1, 2],
                m[:, 0, 2] - m[:, 2, 0],
            ],
            [
                m[:, 2, 0] + m[:, 0, 2],
                m[:, 2, 1] + m[:, 1, 2],
                1 - tr + 2 * m[:, 2, 2],
                m[:, 1, 0] - m[:, 0, 1],
            ],
            [m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1], 1 + tr],
        ]
    )  # (case, component, n)
    choice = np.argmax(np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], tr], axis=-1), axis=-1)
    quat = cands[choice, :, np.arange(len(m))]  # (n, 4)
    quat = _canonical(quat / np.linalg.norm(quat, axis=-1, keepdims=True))
    return quat.reshape(*batch, 4)


def rotvec_to_quat(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vectors ``(..., 3)`` (axis * angle, rad) -> unit quaternions ``(..., 4)`` xyzw.

    ``qw = cos(angle / 2)``: negative for angles above pi (not made canonical)."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    if rotvec.ndim == 0 or rotvec.shape[-1] != 3:
        raise ValueError(f"rotation vectors must be (..., 3), got shape {rotvec.shape}")
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    small = angle <= _SMALL_ANGLE
    a2 = angle**2
    # sin(a/2)/a; the Taylor branch also avoids 0/0 at a = 0 (the other branch's value is
    # discarded there, its divisor only kept non-zero)
    scale = np.where(small, 0.5 - a2 / 48 + a2**2 / 3840, np.sin(angle / 2) / (angle + small))
    return np.concatenate([rotvec * scale, np.cos(angle / 2)], axis=-1)


def quat_to_rotvec(quat: np.ndarray) -> np.ndarray:
    """Quaternions ``(..., 4)`` xyzw -> rotation vectors ``(..., 3)`` rad, angle in [0, pi].

    Either sign of the quaternion gives the same rotation vector; raises on NaN / inf or a
    zero quaternion."""
    q = _canonical(_unit_quat(quat))
    angle = 2 * np.arctan2(np.linalg.norm(q[..., :3], axis=-1, keepdims=True), q[..., 3:])
    small = angle <= _SMALL_ANGLE
    a2 = angle**2
    # a / sin(a/2), Taylor below the threshold (0/0 at a = 0)
    scale = np.where(small, 2 + a2 / 12 + 7 * a2**2 / 2880, angle / (np.sin(angle / 2) + small))
    return scale * q[..., :3]


def rotvec_to_mat(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vectors ``(..., 3)`` (axis * angle, rad) -> rotation matrices ``(..., 3, 3)``."""
    return quat_to_mat(rotvec_to_quat(rotvec))


def pos_rotmat_to_mat(pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """``pos (..., 3)`` m and rotation matrices ``rot (..., 3, 3)`` -> homogeneous
    ``(..., 4, 4)`` float64. The batch shapes ``...`` must be equal."""
    pos = np.asarray(pos, dtype=np.float64)
    rot = np.asarray(rot, dtype=np.float64)
    if pos.shape[-1:] != (3,) or rot.shape[-2:] != (3, 3):
        raise ValueError(f"pos must be (..., 3) and rot (..., 3, 3), got {pos.shape}, {rot.shape}")
    if pos.shape[:-1] != rot.shape[:-2]:
        raise ValueError(f"pos batch {pos.shape[:-1]} != rotation batch {rot.shape[:-2]}")
    out = np.zeros(pos.shape[:-1] + (4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = pos
    out[..., 3, 3] = 1.0
    return out


def pose_to_mat(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """``pos (..., 3)`` m and ``quat (..., 4)`` xyzw -> homogeneous ``(..., 4, 4)``.

    The batch shapes ``...`` of ``pos`` and ``quat`` must be equal."""
    pos = np.asarray(pos, dtype=np.float64)
    rmat = quat_to_mat(quat)
    if pos.shape[:-1] != rmat.shape[:-2]:
        raise ValueError(f"pos batch {pos.shape[:-1]} != quat batch {rmat.shape[:-2]}")
    return pos_rotmat_to_mat(pos, rmat)


def pose_mats(pos: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """``pos (..., 3)`` m and axis-angle ``rotvec (..., 3)`` rad (``robot0_eef_pos`` and
    ``robot0_eef_rot_axis_angle``) -> homogeneous ``(..., 4, 4)`` float64.

    The batch shapes ``...`` of ``pos`` and ``rotvec`` must be equal (no broadcasting: a
    trajectory ``(N, 3)`` against one rotation ``(3,)`` is a mistake more often than not); a
    ``(B, N)`` batch of robots' trajectories is ``pose_mats(pos (B, N, 3), rotvec (B, N, 3))``.
    """
    pos = np.asarray(pos, dtype=np.float64)
    rotvec = np.asarray(rotvec, dtype=np.float64)
    if pos.shape[:-1] != rotvec.shape[:-1]:
        raise ValueError(f"pos batch {pos.shape[:-1]} != rotvec batch {rotvec.shape[:-1]}")
    return pose_to_mat(pos, rotvec_to_quat(rotvec))


def mat_to_pose(mat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Homogeneous ``(..., 4, 4)`` -> ``(pos (..., 3) m, quat (..., 4) xyzw, qw >= 0)``."""
    mat = np.asarray(mat, dtype=np.float64)
    return mat[..., :3, 3].copy(), mat_to_quat(mat[..., :3, :3])


def pose_to_pos_rotvec(pos: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The dataset's pose encoding: ``(pos (..., 3) m, rotvec (..., 3) rad)``."""
    return np.asarray(pos, dtype=np.float64), quat_to_rotvec(quat)


def invert_pose_mat(mat: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``(..., 4, 4)`` using R^T (exact, no general inverse)."""
    mat = np.asarray(mat, dtype=np.float64)
    rt = np.swapaxes(mat[..., :3, :3], -1, -2)
    out = np.zeros_like(mat)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, mat[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def relative_pose(ref: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """``inv(T_ref) @ T``: ``pose (..., 4, 4)`` expressed in the frame of ``ref (..., 4, 4)``.

    ``ref`` broadcasts against ``pose`` (numpy's matmul rule), so a trajectory ``(T, 4, 4)``
    relative to its current frame is ``relative_pose(traj[t], traj)``, and a batch ``(B, T, 4,
    4)`` relative to each one's last frame is ``relative_pose(traj[:, -1:], traj)``.
    """
    return invert_pose_mat(ref) @ np.asarray(pose, dtype=np.float64)


def mat_to_rot6d(mat: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> rot6d ``(..., 6)``: the first two rows (UMI)."""
    mat = np.asarray(mat)
    return mat[..., :2, :].reshape(*mat.shape[:-2], 6).copy()


def _gram_schmidt(d6: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(rotations (..., 3, 3), |row 1| (..., 1), |row 2 minus its part along row 1| (..., 1))``."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    b1 = a1 / np.maximum(n1, 1e-12)
    a2p = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    n2 = np.linalg.norm(a2p, axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):  # degenerate rows: the caller decides
        b2 = a2p / n2
    return np.stack([b1, b2, np.cross(b1, b2)], axis=-2), n1, n2


def rot6d_to_mat(d6: np.ndarray, *, degenerate: str = "raise", eps: float = 1e-9) -> np.ndarray:
    """rot6d ``(..., 6)`` -> rotation matrices ``(..., 3, 3)`` by Gram-Schmidt on the rows.

    Works for non-orthonormal inputs (network outputs). A rot6d is degenerate (it defines no
    rotation) when its first row's norm, or the norm of its second row less its component
    along the first, is below ``eps``. ``degenerate="raise"`` raises ``ValueError`` on one;
    ``"identity"`` gives the identity rotation for those and converts the rest (a runtime that
    must always command something).
    """
    if degenerate not in ("raise", "identity"):
        raise ValueError(f"degenerate must be 'raise' or 'identity', got {degenerate!r}")
    d6 = np.asarray(d6, dtype=np.float64)
    if d6.ndim == 0 or d6.shape[-1] != 6:
        raise ValueError(f"rot6d must be (..., 6), got shape {d6.shape}")
    mat, n1, n2 = _gram_schmidt(d6)
    bad = (n1 < eps) | (n2 < eps)
    if np.any(bad):
        if degenerate == "raise":
            raise ValueError("degenerate rot6d: the two rows are zero or parallel")
        mat, _, _ = _gram_schmidt(np.where(bad, _IDENTITY_ROT6D, d6))
    return mat


def quat_continuity(quat: np.ndarray) -> np.ndarray:
    """Flip signs along a trajectory ``(N, 4)`` so that consecutive quaternions have q_i . q_{i-1} >= 0.

    q and -q are the same rotation; component-wise interpolation or filtering across a flip
    passes through a wrong rotation, so trajectories are made continuous first.
    """
    quat = np.array(quat, dtype=np.float64, copy=True)
    if quat.ndim != 2 or quat.shape[1] != 4:
        raise ValueError(f"expected a quaternion trajectory (N, 4), got {quat.shape}")
    if len(quat) < 2:
        return quat
    dots = np.sum(quat[1:] * quat[:-1], axis=-1)
    # A flip at step i changes the sign of every later sample: cumulative parity.
    flips = np.concatenate([[0], np.cumsum(dots < 0)]) % 2
    quat[flips == 1] *= -1.0
    return quat


def interpolate_poses(
    times: np.ndarray,
    pos: np.ndarray,
    quat_xyzw: np.ndarray,
    query_times: np.ndarray,
    extrapolate: str = "raise",
) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate a pose trajectory at arbitrary times.

    Args:
      times: ``(N,)`` strictly increasing sample times, s.
      pos: ``(N, 3)`` positions, m.
      quat_xyzw: ``(N, 4)`` orientations (any sign; sign continuity is handled by slerp).
      query_times: ``(M,)`` times to evaluate, s.
      extrapolate: ``"raise"`` (default) errors on a query outside ``[times[0], times[-1]]``;
        ``"clamp"`` holds the first / last pose.

    Returns:
      ``(pos (M, 3), quat (M, 4))``: linear interpolation of position, spherical linear
      interpolation (slerp, shortest arc, as scipy's ``Slerp``) of rotation. Quaternions are
      returned sign-continuous along the query order.
    """
    times = np.asarray(times, dtype=np.float64)
    pos = np.asarray(pos, dtype=np.float64)
    quat_xyzw = np.asarray(quat_xyzw, dtype=np.float64)
    query = np.asarray(query_times, dtype=np.float64)
    if times.ndim != 1 or len(times) < 1:
        raise ValueError(f"times must be (N,) with N >= 1, got {times.shape}")
    if pos.shape != (len(times), 3) or quat_xyzw.shape != (len(times), 4):
        raise ValueError(
            f"pos {pos.shape} and quat {quat_xyzw.shape} must be (N, 3) and (N, 4) with N={len(times)}"
        )
    if not (np.all(np.isfinite(times)) and np.all(np.isfinite(pos)) and np.all(np.isfinite(query))):
        raise ValueError("times, positions and query times must be finite")
    bad = np.nonzero(np.diff(times) <= 0)[0]
    if len(bad):
        i = int(bad[0])
        raise ValueError(
            f"times must be strictly increasing: times[{i}]={times[i]!r} >= times[{i + 1}]={times[i + 1]!r}"
        )
    if extrapolate not in ("raise", "clamp"):
        raise ValueError(f"extrapolate must be 'raise' or 'clamp', got {extrapolate!r}")
    outside = (query < times[0]) | (query > times[-1])
    if extrapolate == "raise" and np.any(outside):
        j = int(np.nonzero(outside)[0][0])
        raise ValueError(
            f"query time {query[j]!r} (index {j}) is outside the trajectory [{times[0]!r}, {times[-1]!r}]"
        )
    q = np.clip(query, times[0], times[-1])
    out_pos = np.stack([np.interp(q, times, pos[:, k]) for k in range(3)], axis=-1)
    keys = _unit_quat(quat_xyzw)
    if len(times) == 1:
        out_quat = np.repeat(keys, len(q), axis=0)
    else:
        # Segment i rotates from key i by a fraction of the rotation vector of key i+1 seen
        # from key i; quat_to_rotvec's angle in [0, pi] makes that the shorter arc whatever
        # the keys' signs.
        inv = keys[:-1] * np.array([-1.0, -1.0, -1.0, 1.0])
        arcs = quat_to_rotvec(_quat_compose(inv, keys[1:]))
        # a query at times[k] (k > 0) ends segment k-1; times[0] starts segment 0
        seg = np.clip(np.searchsorted(times, q) - 1, 0, len(times) - 2)
        alpha = (q - times[seg]) / np.diff(times)[seg]
        out_quat = _quat_compose(keys[seg], rotvec_to_quat(arcs[seg] * alpha[:, None]))
    if len(out_quat) > 1:
        out_quat = quat_continuity(out_quat)
    return out_pos, out_quat
