"""SE(3) helpers on numpy.

Conventions (fixed by docs/design.md):
- positions in metres, angles in radians, times in seconds;
- quaternions are ``[qx, qy, qz, qw]`` (scipy's scalar-last order);
- a pose is either ``(pos (..., 3), quat (..., 4))`` or a homogeneous matrix ``(..., 4, 4)``;
- rot6d follows UMI: the first two *rows* of the rotation matrix, flattened ``(..., 6)``.

Rotations go through ``scipy.spatial.transform.Rotation`` wherever it has the operation.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

__all__ = [
    "quat_to_mat",
    "mat_to_quat",
    "rotvec_to_quat",
    "quat_to_rotvec",
    "pose_to_mat",
    "mat_to_pose",
    "invert_pose_mat",
    "relative_pose",
    "mat_to_rot6d",
    "rot6d_to_mat",
    "quat_continuity",
    "interpolate_poses",
    "pose_to_pos_rotvec",
]


def _as_rotation(quat: np.ndarray) -> tuple[Rotation, tuple[int, ...]]:
    quat = np.asarray(quat, dtype=np.float64)
    if quat.shape[-1] != 4:
        raise ValueError(f"quaternion must have a last axis of 4 (xyzw), got shape {quat.shape}")
    if not np.all(np.isfinite(quat)):
        raise ValueError("quaternion contains NaN or inf")
    return Rotation.from_quat(quat.reshape(-1, 4)), quat.shape[:-1]


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    """Quaternion(s) ``(..., 4)`` xyzw -> rotation matrices ``(..., 3, 3)``."""
    rot, batch = _as_rotation(quat)
    return rot.as_matrix().reshape(*batch, 3, 3)


def mat_to_quat(mat: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` xyzw (qw >= 0)."""
    mat = np.asarray(mat, dtype=np.float64)
    batch = mat.shape[:-2]
    quat = Rotation.from_matrix(mat.reshape(-1, 3, 3)).as_quat(canonical=True)
    return quat.reshape(*batch, 4)


def rotvec_to_quat(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vectors ``(..., 3)`` (axis * angle, rad) -> quaternions ``(..., 4)`` xyzw."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    batch = rotvec.shape[:-1]
    return Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_quat().reshape(*batch, 4)


def quat_to_rotvec(quat: np.ndarray) -> np.ndarray:
    """Quaternions ``(..., 4)`` xyzw -> rotation vectors ``(..., 3)``, angle in [0, pi]."""
    rot, batch = _as_rotation(quat)
    return rot.as_rotvec().reshape(*batch, 3)


def pose_to_mat(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """``pos (..., 3)`` m and ``quat (..., 4)`` xyzw -> homogeneous ``(..., 4, 4)``."""
    pos = np.asarray(pos, dtype=np.float64)
    rmat = quat_to_mat(quat)
    if pos.shape[:-1] != rmat.shape[:-2]:
        raise ValueError(f"pos batch {pos.shape[:-1]} != quat batch {rmat.shape[:-2]}")
    out = np.zeros(pos.shape[:-1] + (4, 4))
    out[..., :3, :3] = rmat
    out[..., :3, 3] = pos
    out[..., 3, 3] = 1.0
    return out


def mat_to_pose(mat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Homogeneous ``(..., 4, 4)`` -> ``(pos (..., 3), quat (..., 4) xyzw)``."""
    mat = np.asarray(mat, dtype=np.float64)
    return mat[..., :3, 3].copy(), mat_to_quat(mat[..., :3, :3])


def pose_to_pos_rotvec(pos: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The dataset's pose encoding: ``(pos (..., 3), rotvec (..., 3))``."""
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

    ``ref`` broadcasts, so a trajectory ``(T, 4, 4)`` relative to its current frame is
    ``relative_pose(traj[t], traj)``.
    """
    return invert_pose_mat(ref) @ np.asarray(pose, dtype=np.float64)


def mat_to_rot6d(mat: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> rot6d ``(..., 6)``: the first two rows (UMI)."""
    mat = np.asarray(mat)
    return mat[..., :2, :].reshape(*mat.shape[:-2], 6).copy()


def rot6d_to_mat(d6: np.ndarray) -> np.ndarray:
    """rot6d ``(..., 6)`` -> rotation matrices ``(..., 3, 3)`` by Gram-Schmidt on the rows.

    Works for non-orthonormal inputs (network outputs); raises on degenerate ones.
    """
    d6 = np.asarray(d6, dtype=np.float64)
    a1, a2 = d6[..., :3], d6[..., 3:]
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    b1 = a1 / np.maximum(n1, 1e-12)
    a2p = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    n2 = np.linalg.norm(a2p, axis=-1, keepdims=True)
    if np.any(n1 < 1e-9) or np.any(n2 < 1e-9):
        raise ValueError("degenerate rot6d: the two rows are zero or parallel")
    b2 = a2p / n2
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-2)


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
      interpolation (scipy ``Slerp``, shortest arc) of rotation. Quaternions are returned
      sign-continuous along the query order.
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
    rot, _ = _as_rotation(quat_xyzw)
    if len(times) == 1:
        out_quat = np.repeat(rot.as_quat(), len(q), axis=0)
    else:
        out_quat = Slerp(times, rot)(q).as_quat()
    if len(out_quat) > 1:
        out_quat = quat_continuity(out_quat)
    return out_pos, out_quat
