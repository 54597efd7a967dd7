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
from functools import cache, cached_property

import cv2
import numpy as np

__all__ = ["OBJECT_KINDS", "SceneObject", "WristCamera", "CAMERA_IN_TCP", "tcp_rotation"]

OBJECT_KINDS = ("sphere", "cylinder", "box_edge", "soft_ball", "fabric")
CAMERA_IN_TCP = np.array([0.0, -0.080, -0.10365])
FINGER_LENGTH = 0.07  # m, visible finger behind the pad
PAD_HALF = (0.0122, 0.0092)  # m, half extent of a 9DTact pad along (z, y) of the TCP frame

# a prism's 8 corners in units of its half extents, x slowest; the odd rows are its +z face
_CORNER_SIGNS = np.array(
    [(sx, sy, sz) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float
)
_TOP_FACE = [1, 3, 5, 7]
_WEAVE = np.linspace(0.1, 0.9, 7)  # where the fabric's stripes cross its top face
# the fingers, TCP frame: each finger's box (x in, x out) x (y) x (z) and its pad (y) x (z)
_FINGER_YZ = np.array(
    [(y, z) for y in (-PAD_HALF[1], PAD_HALF[1]) for z in (-FINGER_LENGTH, PAD_HALF[0])]
)
_PAD_YZ = np.array(
    [(y, z) for y in (-PAD_HALF[1], PAD_HALF[1]) for z in (-PAD_HALF[0], PAD_HALF[0])]
)


@cache
def _table_shade() -> np.ndarray:
    """The table texture's shading ``(480, 480)`` float64, in [0.7, 1.15]: a checker of 16 px
    tiles with grain. It is the same for every camera; each multiplies it by its tile colour."""
    ii, jj = np.indices((480, 480))
    check = (((ii // 16) + (jj // 16)) % 2).astype(np.float32)
    grain = 0.15 * np.sin(jj / 3.0 + 2.0 * np.sin(ii / 17.0))
    shade = 0.85 + 0.15 * check + grain
    shade.flags.writeable = False
    return shade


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

    # what every draw needs, worked out at the first (a SceneObject is not changed once drawn)
    @cached_property
    def corners(self) -> np.ndarray:
        """The prism's 8 corners ``(8, 3)`` m, object frame (x slowest, the odd rows ``+z``)."""
        return _CORNER_SIGNS * np.asarray(self.extent, np.float64)

    @cached_property
    def shades(self) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
        """``(lit, dark)`` RGB, 0-255 each: the colour and the rest drawn at 60 %."""
        return tuple(int(c) for c in self.colour), tuple(int(c * 0.6) for c in self.colour)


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
        # shade * tile stays inside (0, 255), so each plane truncates to uint8 as it is
        shade = _table_shade()
        self.texture = cv2.merge([(shade * t).astype(np.uint8) for t in tile])
        self.wall = np.array(rng.integers(90, 220, size=3), dtype=np.float64)
        self._wall_rgb = tuple(self.wall.tolist())
        px = 2 * self.tex_extent / n
        self.tex_to_world = np.array(
            [[px, 0, -self.tex_extent], [0, px, -self.tex_extent], [0, 0, 1.0]]
        )
        self.u = np.arange(self.w, dtype=np.float64)[None, :]
        self.v = np.arange(self.h, dtype=np.float64)[:, None]
        self._corner_u = np.array([0.0, self.w - 1, 0.0, self.w - 1])
        self._corner_v = np.array([0.0, 0.0, self.h - 1, self.h - 1])
        self._fingers: tuple[float, list] | None = None  # (width, its polygons) of the last draw

    def _project(self, pts_cam: np.ndarray) -> np.ndarray | None:
        """Pixel ``(N, 2)`` of camera-frame points ``(N, 3)`` m; None if one is not in front."""
        pts = np.asarray(pts_cam, np.float64).reshape(-1, 3)
        if pts[:, 2].min() < 0.01:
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
        plane = np.empty((3, 3))  # the columns r_cw[:, 0], r_cw[:, 1], t_cw
        plane[:, :2] = r_cw[:, :2]
        plane[:, 2] = t_cw
        hom = self.K @ plane @ self.tex_to_world
        img = cv2.warpPerspective(
            self.texture,
            hom,
            (self.w, self.h),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=self._wall_rgb,
        )
        # pixels whose ray does not hit the table in front of the camera show the wall
        a, b, c = (r_wc @ self.Kinv)[2]  # world-z of the ray through (u, v): linear in u, v
        # (rounded, still monotone in u and in v: the image's largest is at one of its corners)
        if (a * self._corner_u + b * self._corner_v + c >= -1e-6).any():
            behind = a * self.u + b * self.v + c >= -1e-6
            img[behind] = self.wall.astype(np.uint8)
        for other, pos, rot in extras:
            self._draw_object(img, other, pos, rot, r_cw, t_cw)
        if draw_obj:
            self._draw_object(img, obj, obj_pos, obj_rot, r_cw, t_cw)
        self._draw_fingers(img, width)
        noisy = rng.standard_normal(img.shape, dtype=np.float32)
        noisy *= np.float32(2.0)
        noisy += img
        np.clip(noisy, 0, 255, out=noisy)
        return noisy.astype(np.uint8)

    def _draw_object(self, img, obj, obj_pos, obj_rot, r_cw, t_cw) -> None:
        colour, dark = obj.shades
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
        world = obj.corners @ obj_rot.T + obj_pos
        cam = world @ r_cw.T + t_cw
        uv = self._project(cam)
        if uv is None:
            return
        hull = cv2.convexHull(np.round(uv).astype(np.int32))
        cv2.fillConvexPoly(img, hull, dark, cv2.LINE_AA)
        uvt = uv[_TOP_FACE]  # +z face (what the camera looking down sees): 4 of the 8 corners
        quad = cv2.convexHull(np.round(uvt).astype(np.int32))
        cv2.fillConvexPoly(img, quad, colour, cv2.LINE_AA)
        if obj.kind == "fabric":  # weave stripes
            for k in _WEAVE:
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

    def _finger_polygons(self, width: float) -> list[tuple[np.ndarray, tuple[int, int, int]]]:
        """``(hull (N, 1, 2) int32 px, RGB)`` to fill, in order: each finger, then its pad."""
        polygons = []
        for side in (-1.0, 1.0):
            x_in = side * width / 2
            x_out = side * (width / 2 + 0.012)
            pts = np.empty((8, 3))
            pts[:4, 0], pts[4:, 0] = x_in, x_out
            pts[:4, 1:] = pts[4:, 1:] = _FINGER_YZ
            uv = self._project(pts - CAMERA_IN_TCP)
            if uv is None:
                continue
            polygons.append((cv2.convexHull(np.round(uv).astype(np.int32)), (45, 45, 50)))
            pad = np.empty((4, 3))
            pad[:, 0], pad[:, 1:] = x_in, _PAD_YZ
            uvp = self._project(pad - CAMERA_IN_TCP)
            if uvp is not None:
                polygons.append((cv2.convexHull(np.round(uvp).astype(np.int32)), (200, 200, 190)))
        return polygons

    def _draw_fingers(self, img, width: float) -> None:
        # they are fixed in the camera: their polygons change only with the width
        if self._fingers is None or self._fingers[0] != width:
            self._fingers = (width, self._finger_polygons(width))
        for hull, colour in self._fingers[1]:
            cv2.fillConvexPoly(img, hull, colour, cv2.LINE_AA)


def tcp_rotation(yaw: float, tilt: float) -> np.ndarray:
    """World rotation of a top-down TCP: approach (z) down, rotated by ``yaw`` about the world
    z axis and tilted by ``tilt`` about its own closing axis (x)."""
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    down = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    ct, st = np.cos(tilt), np.sin(tilt)
    rx = np.array([[1.0, 0, 0], [0, ct, -st], [0, st, ct]])
    return rz @ down @ rx
