"""The fixed transform from the tracked Quest controller to the gripper TCP, and its calibration.

Frames: ``T_a_b`` (4, 4) maps points in frame b to frame a (the pose of b in a). The AR
stream gives ``T_world_ctrl``; the gripper TCP is ``T_world_tcp = T_world_ctrl @ T_ctrl_tcp``.

The reference device is described by the camera's pose in the controller frame (translation
``camera_offset`` m, rotation ``camera_euler_deg`` as scipy ``'xyz'`` Euler angles in degrees)
and the TCP's offset from the camera (``tcp_offset`` m, camera frame): ``T_ctrl_tcp =
T_ctrl_cam @ T_cam_tcp``. Those values are the defaults; a lab with another mount either edits
them in ``controller.json`` or measures ``T_ctrl_tcp`` with :func:`calibrate`.

:func:`calibrate` solves the hand-eye problem ``T_base_world @ T_world_ctrl_i @ X = T_base_tcp_i``
for the unknown ``X = T_ctrl_tcp`` and the unknown AR-world -> base transform, from a recorded
sequence of controller poses and known TCP poses (e.g. the gripper held by a robot, or a
fixture): OpenCV's ``calibrateHandEye`` (Park-Martin) for the initial guess, then a joint
least-squares refinement over both transforms with ``scipy.optimize.least_squares``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from exumi_jax import geometry

__all__ = ["ControllerTransform", "HandEyeResult", "calibrate", "REFERENCE"]

REFERENCE = {
    "camera_offset": [0.03227652, -0.0598839, -0.0737011],
    "camera_euler_deg": [16.2832578, -1.30209369, 23.76593208],
    "tcp_offset": [0.0, 0.080, 0.10365],
}


def _mat(rot: Rotation, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rot.as_matrix()
    m[:3, 3] = t
    return m


@dataclass
class ControllerTransform:
    """``T_ctrl_tcp`` (4, 4) with where it came from (``source``: reference | config | calibrated)."""

    T_ctrl_tcp: np.ndarray
    source: str = "reference"
    info: dict = field(default_factory=dict)

    @classmethod
    def from_offsets(
        cls,
        camera_offset=REFERENCE["camera_offset"],
        camera_euler_deg=REFERENCE["camera_euler_deg"],
        tcp_offset=REFERENCE["tcp_offset"],
        euler_order: str = "xyz",
        source: str = "config",
    ) -> ControllerTransform:
        rot = Rotation.from_euler(euler_order, camera_euler_deg, degrees=True)
        t_ctrl_cam = _mat(rot, camera_offset)
        t_cam_tcp = _mat(Rotation.identity(), tcp_offset)
        info = {
            "camera_offset": list(map(float, camera_offset)),
            "camera_euler_deg": list(map(float, camera_euler_deg)),
            "euler_order": euler_order,
            "tcp_offset": list(map(float, tcp_offset)),
        }
        return cls(t_ctrl_cam @ t_cam_tcp, source, info)

    @classmethod
    def reference(cls) -> ControllerTransform:
        """The reference exUMI device's values."""
        return cls.from_offsets(source="reference")

    def apply(self, poses: np.ndarray) -> np.ndarray:
        """Controller poses ``(N, 7)`` xyz + xyzw in the world -> TCP poses ``(N, 7)``."""
        poses = np.asarray(poses, np.float64)
        m = geometry.pose_to_mat(poses[..., :3], poses[..., 3:]) @ self.T_ctrl_tcp
        pos, quat = geometry.mat_to_pose(m)
        return np.concatenate([pos, quat], axis=-1)

    def to_json(self, path: str | os.PathLike) -> None:
        doc = {"T_ctrl_tcp": self.T_ctrl_tcp.tolist(), "source": self.source, **self.info}
        Path(path).write_text(json.dumps(doc, indent=2))

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> ControllerTransform:
        """Read ``{"T_ctrl_tcp": 4x4}`` or the offsets form (``camera_offset`` ...)."""
        p = Path(path)
        try:
            doc = json.loads(p.read_text())
            if "T_ctrl_tcp" in doc:
                m = np.asarray(doc["T_ctrl_tcp"], np.float64)
                if m.shape != (4, 4) or not np.allclose(
                    m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-6
                ):
                    raise ValueError("T_ctrl_tcp is not a 4x4 rigid transform")
                info = {k: v for k, v in doc.items() if k not in ("T_ctrl_tcp", "source")}
                return cls(m, doc.get("source", "config"), info)
            return cls.from_offsets(
                doc["camera_offset"],
                doc["camera_euler_deg"],
                doc.get("tcp_offset", [0.0, 0.0, 0.0]),
                doc.get("euler_order", "xyz"),
            )
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise ValueError(f"{p}: not a controller->TCP transform ({err})") from err


@dataclass
class HandEyeResult:
    """``transform``: the estimated T_ctrl_tcp; ``T_base_world``: the AR world in the known frame;
    residual RMS over the samples in metres and degrees."""

    transform: ControllerTransform
    T_base_world: np.ndarray
    pos_rms_m: float
    rot_rms_deg: float


def _residuals(x: np.ndarray, c: np.ndarray, g: np.ndarray) -> np.ndarray:
    X = _mat(Rotation.from_rotvec(x[:3]), x[3:6])
    W = _mat(Rotation.from_rotvec(x[6:9]), x[9:12])
    pred = W @ c @ X
    dpos = pred[:, :3, 3] - g[:, :3, 3]
    drot = Rotation.from_matrix(np.swapaxes(g[:, :3, :3], 1, 2) @ pred[:, :3, :3]).as_rotvec()
    # 0.1 m ~ 1 rad: weight rotation so both terms matter at the scale of a hand-held gripper
    return np.concatenate([dpos, 0.1 * drot], axis=1).ravel()


def calibrate(ctrl_poses: np.ndarray, tcp_poses: np.ndarray) -> HandEyeResult:
    """Estimate ``T_ctrl_tcp`` from ``(N, 7)`` controller poses (AR world) and the ``(N, 7)``
    TCP poses measured in any fixed frame at the same instants. Needs N >= 3 poses with
    rotations about at least two different axes; raises ValueError otherwise."""
    c = geometry.pose_to_mat(np.asarray(ctrl_poses)[:, :3], np.asarray(ctrl_poses)[:, 3:])
    g = geometry.pose_to_mat(np.asarray(tcp_poses)[:, :3], np.asarray(tcp_poses)[:, 3:])
    if len(c) != len(g) or len(c) < 3:
        raise ValueError(f"need >= 3 paired poses, got {len(c)} controller / {len(g)} TCP")
    rel = Rotation.from_matrix(np.swapaxes(c[1:, :3, :3], 1, 2) @ c[:-1, :3, :3]).as_rotvec()
    axes = rel[np.linalg.norm(rel, axis=1) > np.deg2rad(2)]
    if len(axes) < 2 or np.linalg.matrix_rank(axes, tol=np.deg2rad(1)) < 2:
        raise ValueError("the controller poses do not rotate about two different axes")
    # OpenCV's form: T_b_g(i) X T_c_t(i) = const, with gripper <- controller, target2cam <- g^-1
    g_inv = geometry.invert_pose_mat(g)
    r, t = cv2.calibrateHandEye(
        list(c[:, :3, :3]),
        list(c[:, :3, 3]),
        list(g_inv[:, :3, :3]),
        list(g_inv[:, :3, 3]),
        method=cv2.CALIB_HAND_EYE_PARK,
    )
    x0 = _mat(Rotation.from_matrix(r), t.ravel())
    w_all = g @ geometry.invert_pose_mat(c @ x0)
    w0 = _mat(Rotation.from_matrix(w_all[:, :3, :3]).mean(), w_all[:, :3, 3].mean(axis=0))
    init = np.concatenate(
        [
            Rotation.from_matrix(x0[:3, :3]).as_rotvec(),
            x0[:3, 3],
            Rotation.from_matrix(w0[:3, :3]).as_rotvec(),
            w0[:3, 3],
        ]
    )
    sol = least_squares(_residuals, init, args=(c, g), method="lm")
    res = sol.fun.reshape(-1, 6)
    X = _mat(Rotation.from_rotvec(sol.x[:3]), sol.x[3:6])
    W = _mat(Rotation.from_rotvec(sol.x[6:9]), sol.x[9:12])
    pos_rms = float(np.sqrt(np.mean(np.sum(res[:, :3] ** 2, axis=1))))
    rot_rms = float(np.rad2deg(np.sqrt(np.mean(np.sum((res[:, 3:] / 0.1) ** 2, axis=1)))))
    info = {"samples": len(c), "pos_rms_m": pos_rms, "rot_rms_deg": rot_rms}
    return HandEyeResult(ControllerTransform(X, "calibrated", info), W, pos_rms, rot_rms)
