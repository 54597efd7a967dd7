"""A physically grounded renderer of 9DTact frames from contact geometry.

What a 9DTact sensor shows, and how each part is modelled here:

1. *Indentation.* An object pressed into the gel leaves an indentation depth map ``d(u, v)``
   (mm) given by its shape: sphere, cylinder, box edge, soft (deformable) ball, woven fabric.
2. *Darkening.* The gel gets darker where it is indented; the real sensor's
   ``Pixel_to_Depth.npy`` maps darkening (grey levels) to depth, so depth is turned into
   darkening with the inverse of that table (saturating at its last entry).
3. *Bulge.* The displaced gel bulges around the contact: a bright rim, modelled as the
   positive part of ``G_s * d - d`` (volume pushed out of the contact) plus a directional term
   ``l . grad(G_s * d)`` for the sensor's side lighting (the real rim is brighter on one side).
   Gains are fitted to the released 4 mm ball press (``tests/test_sensor_model.py`` checks it).
4. *Shear and twist.* Tangential load drags the gel with the object: the surface moves by
   ``s * w(x)`` (and rotates by ``theta * w(x)`` for twist), ``w`` a Gaussian window over the
   contact, so the imprint is displaced and skewed, and the rim piles up on the leading side.
   Tangential load above ``mu * F_n`` slips: the shear saturates and ``slip`` is set.
5. *Forces.* Winkler (bed-of-springs) gel: ``F_n = k_n * volume`` of the indentation,
   tangential stiffness proportional to the contact area.
6. *Compositing.* The result is laid over the real no-contact reference frame (rectified,
   cropped) with per-pixel read noise and a small per-frame exposure flicker.

Coordinates: a sensor image is ``(H, W)``; ``u`` runs along columns and ``v`` along rows, both
in mm from the image centre. All functions are deterministic given the ``numpy`` Generator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from exumi_jax.data.tactile import TactileCalibration, darkening_table

__all__ = ["SHAPES", "Contact", "ContactState", "SensorModel", "GelParams"]

SHAPES = ("sphere", "cylinder", "box_edge", "soft_ball", "fabric")


MEMO = 4  # contacts whose solve a model keeps (a pad's few, for its render to reuse)


def _norm(x: np.ndarray) -> float:
    """``np.linalg.norm`` of a 1-D float64 array, the same way (its dot, then sqrt) at a tenth
    of the call's cost."""
    return math.sqrt(x.dot(x))


def _clip(x, lo, hi):
    """``np.clip`` of one number, the same way (NaN and signed zeros included), without the
    array call's cost."""
    if x != x:
        return x
    x = x if x >= lo else lo
    return x if (x != x or x <= hi) else hi


def _gradient(f: np.ndarray, d0: float, d1: float) -> tuple[np.ndarray, np.ndarray]:
    """``np.gradient(f, d0, d1)`` of an ``(H, W)`` array (H, W >= 2), the same arithmetic
    (central differences inside, one-sided at the edges) without its generic set-up."""
    g0, g1 = np.empty_like(f), np.empty_like(f)
    g0[1:-1] = (f[2:] - f[:-2]) / (2.0 * d0)
    g0[0] = (f[1] - f[0]) / d0
    g0[-1] = (f[-1] - f[-2]) / d0
    g1[:, 1:-1] = (f[:, 2:] - f[:, :-2]) / (2.0 * d1)
    g1[:, 0] = (f[:, 1] - f[:, 0]) / d1
    g1[:, -1] = (f[:, -1] - f[:, -2]) / d1
    return g0, g1


@dataclass(frozen=True)
class Contact:
    """An object touching one sensor, in that sensor's image plane (immutable: a model keeps
    the solves of the last few contacts it saw, by identity).

    Attributes:
      shape: one of :data:`SHAPES`.
      center_mm: ``(u, v)`` contact centre, mm from the image centre.
      penetration_mm: how far the object's surface is pushed past the undeformed gel, mm.
      radius_mm: sphere / cylinder / ball radius, or edge rounding for ``box_edge``.
      angle_rad: in-plane orientation of a cylinder axis, box edge or fabric weave.
      compliance: share of the squeeze taken by the object itself (0 rigid .. <1 soft).
      tangential_n: ``(2,)`` tangential load the object puts on the gel along ``(u, v)``, N.
      torque_nmm: torque about the sensor normal, N mm.
      texture_period_mm, texture_depth_mm: fabric weave.
    """

    shape: str
    center_mm: tuple[float, float]
    penetration_mm: float
    radius_mm: float
    angle_rad: float = 0.0
    compliance: float = 0.0
    tangential_n: tuple[float, float] = (0.0, 0.0)
    torque_nmm: float = 0.0
    texture_period_mm: float = 1.2
    texture_depth_mm: float = 0.4

    def __post_init__(self) -> None:
        # pairs as tuples of floats, so that nothing a caller keeps can change a contact
        for name in ("center_mm", "tangential_n"):
            u, v = getattr(self, name)
            object.__setattr__(self, name, (float(u), float(v)))


@dataclass
class ContactState:
    """What the contact did: forces (N), centre (normalised [0, 1] image coords), slip."""

    normal_n: float = 0.0
    tangential_n: tuple[float, float] = (0.0, 0.0)
    center_uv: tuple[float, float] = (-1.0, -1.0)  # (-1, -1): no contact
    slip: bool = False
    shear_mm: tuple[float, float] = (0.0, 0.0)
    twist_rad: float = 0.0


@dataclass
class GelParams:
    """Gel and optics constants. Rim gains are fitted to the released ball press."""

    k_normal: float = 0.15  # N per mm^3 of indentation (Winkler foundation)
    k_shear: float = 0.05  # N per mm of shear per mm^2 of contact area
    friction: float = 0.9  # gel-object Coulomb coefficient
    max_shear_mm: float = 1.2
    spread_mm: float = 0.15  # optical / elastic blur of the imprint
    rim_sigma_mm: float = 3.0
    rim_gain: float = 100.0  # grey levels per mm of displaced-volume height
    rim_dir_gain: float = 40.0  # grey levels per unit slope, along the light direction
    light_dir: tuple[float, float] = (0.57, 0.82)  # (u, v) unit vector; rim brightest there
    noise_std: float = 1.2  # grey levels, per pixel
    flicker_std: float = 0.6  # grey levels, per frame
    shear_window: float = 1.3  # window width relative to the contact radius


@dataclass
class SensorModel:
    """Renders grey 9DTact frames at ``shape = (H, W)`` from :class:`Contact` descriptions.

    Args:
      calib: the real sensor calibration (reference frame, mm/px, Pixel_to_Depth).
      shape: output ``(H, W)``; the calibrated crop (345 x 460) is resized to it.
      mirror: flip the reference horizontally (a second sensor from the same calibration).
      gain: reference brightness gain (sensor-to-sensor variation).
    """

    calib: TactileCalibration
    shape: tuple[int, int]
    mirror: bool = False
    gain: float = 1.0
    gel: GelParams = field(default_factory=GelParams)

    def __post_init__(self) -> None:
        h, w = self.shape
        ref = self.calib.reference_gray().astype(np.float32)
        if self.mirror:
            ref = ref[:, ::-1]
        ref = cv2.resize(ref, (w, h), interpolation=cv2.INTER_AREA) * self.gain
        self.ref = np.clip(ref, 0, 255).astype(np.float32)
        self.ref_u8 = np.round(self.ref).astype(np.uint8)
        ch, cw = self.calib.crop_shape
        # mm per output pixel along rows and columns (the crop is resized anisotropically
        # only if the aspect ratio changes)
        self.mm_row = self.calib.mm_per_pixel * ch / h
        self.mm_col = self.calib.mm_per_pixel * cw / w
        self.px_area = self.mm_row * self.mm_col
        self.half_extent = (0.5 * cw * self.calib.mm_per_pixel, 0.5 * ch * self.calib.mm_per_pixel)
        v = (np.arange(h, dtype=np.float32) - (h - 1) / 2) * self.mm_row
        u = (np.arange(w, dtype=np.float32) - (w - 1) / 2) * self.mm_col
        self.vv, self.uu = np.meshgrid(v, u, indexing="ij")
        self._memo: list[tuple] = []  # (contact, what _solve gave), newest first
        self._dark_xp, self._dark_fp = darkening_table(self.calib.pixel_to_depth)

    # ------------------------------------------------------------------ geometry
    def _profile(self, c: Contact, du: np.ndarray, dv: np.ndarray) -> np.ndarray:
        """Indentation depth (mm) at offsets ``(du, dv)`` mm from the contact centre."""
        pen = c.penetration_mm
        if c.shape == "sphere":
            r2 = du * du + dv * dv
            prof = c.radius_mm - np.sqrt(np.maximum(c.radius_mm**2 - r2, 0.0))
            prof = np.where(r2 < c.radius_mm**2, prof, np.inf)
            return np.maximum(pen - prof, 0.0)
        if c.shape == "soft_ball":
            # The ball flattens: the squeeze is shared between ball and gel, so the gel sees a
            # wide contact (total squeeze) but only (1 - compliance) of the depth.
            total = pen / max(1.0 - c.compliance, 1e-3)
            r2 = du * du + dv * dv
            cap = np.maximum(total - r2 / (2 * c.radius_mm), 0.0)
            return pen * np.tanh(cap / pen) if pen > 0 else np.zeros_like(cap)
        ca, sa = np.cos(c.angle_rad), np.sin(c.angle_rad)
        perp = -sa * du + ca * dv  # distance across a cylinder axis / edge / weave
        if c.shape == "cylinder":
            p2 = perp * perp
            prof = c.radius_mm - np.sqrt(np.maximum(c.radius_mm**2 - p2, 0.0))
            prof = np.where(p2 < c.radius_mm**2, prof, np.inf)
            return np.maximum(pen - prof, 0.0)
        if c.shape == "box_edge":
            rho = c.radius_mm  # a 90 degree edge with rounding rho: faces at 45 degrees
            prof = np.sqrt(perp * perp + rho * rho) - rho
            return np.maximum(pen - prof, 0.0)
        if c.shape == "fabric":
            # a gently curved woven patch: weave ridges modulate the depth
            along = ca * du + sa * dv
            k = 2 * np.pi / c.texture_period_mm
            weave = 0.5 * (np.cos(k * along) * np.cos(k * perp) + 1.0)
            r2 = du * du + dv * dv
            base = pen - r2 / (2 * c.radius_mm)
            return np.maximum(base - c.texture_depth_mm * (1.0 - weave), 0.0)
        raise ValueError(f"unknown contact shape {c.shape!r}; expected one of {SHAPES}")

    # ------------------------------------------------------------------ mechanics
    def solve(self, c: Contact) -> tuple[np.ndarray, ContactState]:
        """Indentation of the *unsheared* contact ``(H, W)`` mm and the resulting forces, shear
        and slip. A contact solved again (the pad reader's solve, then the render's)
        returns the first result: treat the depth map as read-only."""
        solved = self._solved(c)
        return solved[0], solved[1]

    def _solved(self, c: Contact) -> tuple:
        """``(depth (H, W) mm, state, du (H, W) mm, dv (H, W) mm, area mm^2)`` of ``c``, from
        the memo of the last few contacts solved when ``c`` is one of them."""
        for entry in self._memo:
            if entry[0] is c:
                return entry[1]
        solved = self._solve(c)
        self._memo = [(c, solved), *self._memo[: MEMO - 1]]
        return solved

    def _solve(self, c: Contact) -> tuple:
        du = self.uu - c.center_mm[0]
        dv = self.vv - c.center_mm[1]
        depth = self._profile(c, du, dv)
        area = float(np.count_nonzero(depth > 1e-3)) * self.px_area
        total = depth.sum()
        volume = float(total) * self.px_area
        state = ContactState()
        if area <= 0.0:
            return depth, state, du, dv, area
        fn = self.gel.k_normal * volume
        k_t = self.gel.k_shear * area
        ft = np.asarray(c.tangential_n, dtype=np.float64)
        limit = self.gel.friction * fn
        slip = False
        norm = _norm(ft)
        if norm > limit:
            ft = ft / norm * limit
            slip = True
        shear = ft / k_t
        ns = _norm(shear)
        if ns > self.gel.max_shear_mm:
            shear *= self.gel.max_shear_mm / ns
        a_eff = np.sqrt(area / np.pi)
        tau_max = self.gel.friction * fn * (2.0 / 3.0) * a_eff
        tau = float(_clip(c.torque_nmm, -tau_max, tau_max))
        slip = slip or abs(c.torque_nmm) > tau_max
        twist = tau / (k_t * 0.5 * a_eff**2)
        twist = float(_clip(twist, -0.35, 0.35))
        w = depth / total
        cu = float((self.uu * w).sum())
        cv = float((self.vv * w).sum())
        eu, ev = self.half_extent
        state = ContactState(
            normal_n=fn,
            tangential_n=(float(ft[0]), float(ft[1])),
            center_uv=(
                float(_clip((cu + shear[0]) / (2 * eu) + 0.5, 0.0, 1.0)),
                float(_clip((cv + shear[1]) / (2 * ev) + 0.5, 0.0, 1.0)),
            ),
            slip=bool(slip),
            shear_mm=(float(shear[0]), float(shear[1])),
            twist_rad=twist,
        )
        return depth, state, du, dv, area

    def sheared_depth(self, c: Contact, state: ContactState, depth0: np.ndarray) -> np.ndarray:
        """Depth seen after the gel surface moved by ``w(x) * (shear + twist x (x - c))``.

        The image at ``x`` shows gel that came from ``x - disp(x)``; for small displacements
        evaluating the profile at ``x - disp(x)`` is the exact backward warp.
        """
        if state.shear_mm == (0.0, 0.0) and state.twist_rad == 0.0:
            return depth0
        du = self.uu - c.center_mm[0]
        dv = self.vv - c.center_mm[1]
        area = np.count_nonzero(depth0 > 1e-3) * self.px_area
        return self._sheared(c, state, depth0, du, dv, area)

    def _sheared(self, c, state, depth0, du, dv, area) -> np.ndarray:
        """:meth:`sheared_depth` given the offsets ``du, dv (H, W)`` mm from the contact centre
        and the area ``depth0`` covers, mm^2."""
        if state.shear_mm == (0.0, 0.0) and state.twist_rad == 0.0:
            return depth0
        a_eff = max(np.sqrt(area / np.pi), 0.5)
        sig = self.gel.shear_window * a_eff
        win = np.exp(-(du * du + dv * dv) / (2 * sig * sig))
        th = state.twist_rad
        # displacement: translation + rotation about the contact centre
        disp_u = win * (state.shear_mm[0] + (np.cos(th) - 1) * du - np.sin(th) * dv)
        disp_v = win * (state.shear_mm[1] + np.sin(th) * du + (np.cos(th) - 1) * dv)
        return self._profile(c, du - disp_u, dv - disp_v)

    # ------------------------------------------------------------------ optics
    def _blur(self, img: np.ndarray, sigma_mm: float) -> np.ndarray:
        sx, sy = sigma_mm / self.mm_col, sigma_mm / self.mm_row
        factor = int(min(sx, sy) // 4)
        if factor >= 2:
            # wide, smooth blurs are computed at a reduced size: same result, a fraction of the cost
            h, w = img.shape
            small = cv2.resize(
                img, (max(w // factor, 1), max(h // factor, 1)), interpolation=cv2.INTER_AREA
            )
            fy, fx = h / small.shape[0], w / small.shape[1]
            small = cv2.GaussianBlur(small, (0, 0), sigmaX=sx / fx, sigmaY=sy / fy)
            return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
        return cv2.GaussianBlur(img, (0, 0), sigmaX=max(sx, 0.3), sigmaY=max(sy, 0.3))

    def intensity_change(self, depth: np.ndarray) -> np.ndarray:
        """Grey-level change (negative = darker) caused by an indentation map (mm)."""
        depth = self._blur(depth.astype(np.float32), self.gel.spread_mm)
        # depth_to_darkening with its table built once
        dark = np.interp(depth.astype(np.float64), self._dark_xp, self._dark_fp, left=0.0)
        dark = dark.astype(np.float32)
        wide = self._blur(depth, self.gel.rim_sigma_mm)
        # the displaced gel bulges where nothing presses it (not inside a textured contact)
        free = np.exp(-depth / 0.02)
        bulge = np.maximum(wide - depth, 0.0) * self.gel.rim_gain
        gv, gu = _gradient(wide, self.mm_row, self.mm_col)
        lu, lv = self.gel.light_dir
        slope = -(lu * gu + lv * gv)  # rising toward the light on the far side of the dent
        bulge = (bulge + np.maximum(slope, 0.0) * self.gel.rim_dir_gain) * free
        return bulge - dark

    def render(
        self, contacts: list[Contact] | Contact | None, rng: np.random.Generator
    ) -> tuple[np.ndarray, ContactState]:
        """One grey frame ``(H, W)`` uint8 and the contact state (of the deepest contact)."""
        if isinstance(contacts, Contact):
            contacts = [contacts]
        state = ContactState()
        img = self.ref.copy()
        if contacts:
            depth = np.zeros(self.shape, np.float32)
            best = 0.0
            for c in contacts:
                d0, st, du, dv, area = self._solved(c)
                if st.normal_n > 0:
                    depth = np.maximum(depth, self._sheared(c, st, d0, du, dv, area))
                    if st.normal_n > best:
                        best, state = st.normal_n, st
            if np.any(depth > 0):
                img += self.intensity_change(depth)
        img += rng.normal(0.0, self.gel.flicker_std)
        img += rng.standard_normal(self.shape, dtype=np.float32) * np.float32(self.gel.noise_std)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8), state

    def reference(self) -> np.ndarray:
        """The no-contact reference at the output resolution, ``(H, W)`` uint8."""
        return self.ref_u8
