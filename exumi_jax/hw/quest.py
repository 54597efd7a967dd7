"""Meta Quest 3 AR pose messages: parsing and the Unity -> task-frame conversion.

Dialects seen in the field (comma separated text, one message per UDP packet):

- ``WF,x,y,z,qx,qy,qz,qw``: the AR world frame;
- ``EE,<Y|N>,x,y,z,qx,qy,qz,qw``: the controller pose, ``Y`` while recording.

Unity is left-handed with y up; the task frame is right-handed with z up. Swapping y and z
(``Q``, a reflection) converts positions ``p' = Q p`` and rotations ``R' = Q R Q^T`` (a proper
rotation again, since det Q = -1 appears twice). ``parse_message`` never raises: anything it
cannot read gives None, for the receiver to count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from exumi_jax import geometry

__all__ = ["QuestMessage", "parse_message", "unity_to_task", "SWAP_YZ"]

SWAP_YZ = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, 1.0, 0]])


@dataclass(frozen=True)
class QuestMessage:
    """``kind``: ``"world"`` or ``"controller"``; pose in the right-handed z-up frame (m, xyzw)."""

    kind: str
    pos: np.ndarray
    quat: np.ndarray
    recording: bool | None = None


def unity_to_task(pos: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unity (left-handed, y up) position and xyzw quaternion -> right-handed z up."""
    r = geometry.quat_to_mat(np.asarray(quat, np.float64))
    return SWAP_YZ @ np.asarray(pos, np.float64), geometry.mat_to_quat(SWAP_YZ @ r @ SWAP_YZ.T)


def _floats(fields: list[str]) -> list[float] | None:
    try:
        vals = [float(f) for f in fields]
    except ValueError:
        return None
    return vals if all(math.isfinite(v) for v in vals) else None


def parse_message(text: str) -> QuestMessage | None:
    """Parse one message; None for garbage, truncated or non-finite input (never raises)."""
    if not isinstance(text, str):
        return None
    parts = [p.strip() for p in text.strip().split(",")]
    try:
        if parts[0] == "WF" and len(parts) == 8:
            kind, rec, nums = "world", None, parts[1:]
        elif parts[0] == "EE" and len(parts) == 9 and parts[1] in ("Y", "N"):
            kind, rec, nums = "controller", parts[1] == "Y", parts[2:]
        else:
            return None
        vals = _floats(nums)
        if vals is None:
            return None
        q = np.array(vals[3:7])
        n = np.linalg.norm(q)
        if not 0.5 < n < 1.5:  # not a rotation: a corrupted packet
            return None
        pos, quat = unity_to_task(np.array(vals[:3]), q / n)
        return QuestMessage(kind, pos, quat, rec)
    except Exception:  # noqa: BLE001 - the contract is "never raises on bad input"
        return None
