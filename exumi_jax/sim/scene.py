"""The projective wrist (GoPro) camera, what it draws, and the gripper's frames.

:class:`WristCamera` draws the table, the objects (:class:`SceneObject`: a prism or a disc of
a colour; :mod:`exumi_jax.sim.physics.drawing` makes them from the MuJoCo world) and the two
fingers, projected from the TCP pose (OpenCV, no OpenGL).

Frames (docs/design.md units, metres):
- world / task frame: right-handed, z up, the table is the plane z = 0;
- TCP frame = camera axes: x right (the fingers close along x), y down in the image,
  z forward (approach). The TCP is the centre between the two fingertip pads;
- the camera sits at ``CAMERA_IN_TCP`` (the exUMI mount: the TCP is 8 cm below and
  10.4 cm in front of the camera).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["OBJECT_KINDS", "SceneObject", "WristCamera", "CAMERA_IN_TCP", "tcp_rotation"]

OBJECT_KINDS = ("sphere", "cylinder", "box_edge", "soft_ball", "fabric")
CAMERA_IN_TCP = np.array([0.0, -0.080, -0.10365])
FINGER_LENGTH = 0.07  # m, visible finger behind the pad
PAD_HALF = (0.0122, 0.0092)  # m, half extent of a 9DTact pad along (z, y) of the TCP frame


@dataclass
class SceneObject:
    """One object as :class:`WristCamera` draws it; where it is comes with each draw (``pos
    (3,)`` m, ``rot (3, 3)``, world frame).

    Attributes:
      kind: one of :data:`OBJECT_KINDS`: ``sphere`` and ``soft_ball`` are drawn as a shaded
        disc of radius ``extent[0]``; every other kind as the prism of ``extent`` (its ``+z``
        face lit), ``fabric`` with weave stripes on that face.
      extent: ``(3,)`` half extents along x, y, z of the object frame, m.
      colour: RGB, 0-255 each (the lit face; the rest drawn at 60 %).
    """

    kind: str
    extent: np.ndarray
    colour: tuple[int, int, int]


class WristCamera:
    """Pinhole stand-in for the GoPro (``fov_deg`` horizontal) rendering RGB ``(H, W, 3)``.

    It draws the table (a textured plane through a homography), the object (type, size,
    colour) and the two fingers at the current width, all projected from the TCP pose.
    """

    def __init__(
        self, shape: tuple[int, int], fov_deg: float = 100.0, rng: np.random.Generator | None = None
    ):
        rng = rng or np.random.default_rng(0)
        self.h, self.w = shape
        f = 0.5 * self.w / np.tan(np.deg2rad(fov_deg) / 2)
        self.K = np.array([[f, 0, (self.w - 1) / 2], [0, f, (self.h - 1) / 2], [0, 0, 1.0]])
        self.Kinv = np.linalg.inv(self.K)
        # table texture: a checker of 4 cm tiles with grain, 1.2 m square
        n, self.tex_extent = 480, 0.6
        tile = rng.integers(60, 200, size=3)
        ii, jj = np.indices((n, n))
        check = (((ii // 16) + (jj // 16)) % 2).astype(np.float32)
        grain = 0.15 * np.sin(jj / 3.0 + 2.0 * np.sin(ii / 17.0))
        shade = 0.85 + 0.15 * check + grain
        self.texture = np.clip(shade[..., None] * tile[None, None, :], 0, 255).astype(np.uint8)
        self.wall = np.array(rng.integers(90, 220, size=3), dtype=np.float64)
        px = 2 * self.tex_extent / n
        self.tex_to_world = np.array(
            [[px, 0, -self.tex_extent], [0, px, -self.tex_extent], [0, 0, 1.0]]
        )
        self.u = np.arange(self.w, dtype=np.float64)[None, :]
        self.v = np.arange(self.h, dtype=np.float64)[:, None]

    def _project(self, pts_cam: np.ndarray) -> np.ndarray | None:
        pts = np.asarray(pts_cam, np.float64).reshape(-1, 3)
        if np.any(pts[:, 2] < 0.01):
            return None
        uv = (self.K @ (pts / pts[:, 2:3]).T).T[:, :2]
        return uv

    def render(
        self,
        tcp_pos: np.ndarray,
        tcp_rot: np.ndarray,
        width: float,
        obj: SceneObject,
        obj_pos: np.ndarray,
        obj_rot: np.ndarray,
        rng: np.random.Generator,
        extras: tuple = (),
        draw_obj: bool = True,
    ) -> np.ndarray:
        """RGB uint8 ``(H, W, 3)`` for TCP pose ``(tcp_pos (3,), tcp_rot (3, 3))`` in the world.

        ``extras``: further ``(SceneObject, pos (3,), rot (3, 3))`` drawn before ``obj``, in
        order (a task's fixtures: drawer, plate, cup); ``draw_obj=False`` leaves ``obj`` out
        (an object the fingers hide)."""
        r_wc = tcp_rot  # camera axes = TCP axes
        t_wc = tcp_pos + tcp_rot @ CAMERA_IN_TCP
        r_cw = r_wc.T
        t_cw = -r_cw @ t_wc
        # table through the homography of z = 0
        hom = self.K @ np.column_stack([r_cw[:, 0], r_cw[:, 1], t_cw]) @ self.tex_to_world
        img = cv2.warpPerspective(
            self.texture,
            hom,
            (self.w, self.h),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=tuple(self.wall.tolist()),
        )
        # pixels whose ray does not hit the table in front of the camera show the wall
        a, b, c = (r_wc @ self.Kinv)[2]  # world-z of the ray through (u, v): linear in u, v
        behind = a * self.u + b * self.v + c >= -1e-6
        if behind.any():
            img[behind] = self.wall.astype(np.uint8)
        for other, pos, rot in extras:
            self._draw_object(img, other, pos, rot, r_cw, t_cw)
        if draw_obj:
            self._draw_object(img, obj, obj_pos, obj_rot, r_cw, t_cw)
        self._draw_fingers(img, width)
        noisy = img.astype(np.float32) + rng.standard_normal(
            img.shape, dtype=np.float32
        ) * np.float32(2.0)
        return np.clip(noisy, 0, 255).astype(np.uint8)

    def _draw_object(self, img, obj, obj_pos, obj_rot, r_cw, t_cw) -> None:
        colour = tuple(int(c) for c in obj.colour)
        dark = tuple(int(c * 0.6) for c in obj.colour)
        centre_cam = r_cw @ obj_pos + t_cw
        if centre_cam[2] < 0.02:
            return
        if obj.kind in ("sphere", "soft_ball"):
            uv = self._project(centre_cam)
            rad = self.K[0, 0] * obj.extent[0] / centre_cam[2]
            if uv is None or rad < 0.5:
                return
            c = tuple(int(round(x)) for x in uv[0])
            cv2.circle(img, c, int(round(rad)), dark, -1, cv2.LINE_AA)
            cv2.circle(
                img,
                (c[0] - int(rad * 0.15), c[1] - int(rad * 0.15)),
                max(int(round(rad * 0.8)), 1),
                colour,
                -1,
                cv2.LINE_AA,
            )
            return
        # boxes, cylinders (drawn as their bounding prism) and cloth: project the 8 corners
        ex = obj.extent
        corners = np.array(
            [
                [sx * ex[0], sy * ex[1], sz * ex[2]]
                for sx in (-1, 1)
                for sy in (-1, 1)
                for sz in (-1, 1)
            ]
        )
        world = corners @ obj_rot.T + obj_pos
        cam = world @ r_cw.T + t_cw
        uv = self._project(cam)
        if uv is None:
            return
        hull = cv2.convexHull(np.round(uv).astype(np.int32))
        cv2.fillConvexPoly(img, hull, dark, cv2.LINE_AA)
        top = cam[[1, 3, 5, 7]]  # +z face: what the camera looking down sees
        uvt = self._project(top)
        if uvt is not None:
            quad = cv2.convexHull(np.round(uvt).astype(np.int32))
            cv2.fillConvexPoly(img, quad, colour, cv2.LINE_AA)
            if obj.kind == "fabric":  # weave stripes
                for k in np.linspace(0.1, 0.9, 7):
                    a = uvt[0] + k * (uvt[1] - uvt[0])
                    b = uvt[2] + k * (uvt[3] - uvt[2])
                    cv2.line(
                        img,
                        tuple(np.round(a).astype(int)),
                        tuple(np.round(b).astype(int)),
                        dark,
                        1,
                        cv2.LINE_AA,
                    )

    def _draw_fingers(self, img, width: float) -> None:
        for side in (-1.0, 1.0):
            x_in = side * width / 2
            x_out = side * (width / 2 + 0.012)
            pts = []
            for x in (x_in, x_out):
                for y in (-PAD_HALF[1], PAD_HALF[1]):
                    for z in (-FINGER_LENGTH, PAD_HALF[0]):
                        pts.append(np.array([x, y, z]) - CAMERA_IN_TCP)
            uv = self._project(np.array(pts))
            if uv is None:
                continue
            hull = cv2.convexHull(np.round(uv).astype(np.int32))
            cv2.fillConvexPoly(img, hull, (45, 45, 50), cv2.LINE_AA)
            pad = [
                np.array([x_in, y, z]) - CAMERA_IN_TCP
                for y in (-PAD_HALF[1], PAD_HALF[1])
                for z in (-PAD_HALF[0], PAD_HALF[0])
            ]
            uvp = self._project(np.array(pad))
            if uvp is not None:
                cv2.fillConvexPoly(
                    img,
                    cv2.convexHull(np.round(uvp).astype(np.int32)),
                    (200, 200, 190),
                    cv2.LINE_AA,
                )


def tcp_rotation(yaw: float, tilt: float) -> np.ndarray:
    """World rotation of a top-down TCP: approach (z) down, rotated by ``yaw`` about the world
    z axis and tilted by ``tilt`` about its own closing axis (x)."""
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    down = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    ct, st = np.cos(tilt), np.sin(tilt)
    rx = np.array([[1.0, 0, 0], [0, ct, -st], [0, st, ct]])
    return rz @ down @ rx
