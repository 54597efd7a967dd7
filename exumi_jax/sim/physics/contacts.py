"""Each 9DTact pad's contact, read from MuJoCo, in the sensor model's terms.

For a pad, every MuJoCo contact between its gel box and an object (``data.contact``, forces from
``mujoco.mj_contactForce``) is expressed in the pad's image frame ``(u, v, w = u x v)`` (the
``pad_left`` / ``pad_right`` sites, :mod:`~exumi_jax.sim.physics.scene`):

- normal force (N): the sum over the pad's contact points;
- tangential force ``(F_u, F_v)`` (N) and torque about ``w`` (N mm): the load the object puts
  on the gel; the torque is the points' tangential forces about their centre plus their
  torsional friction;
- centre: the force-weighted mean of the points, in the pad's normalised image coordinates
  ``[0, 1]^2`` (``(-1, -1)``: no contact);
- slip: the object's sliding speed over the gel at the contact points (force-weighted mean of
  the tangential relative speed, a turn about ``w`` counted over :data:`PATCH_RADIUS`) above
  :data:`SLIP_SPEED`. A speed, not "the tangential force is at the friction cone's edge": slip
  is the object moving over the gel (what the imprint shows and what the tasks mean), and the
  force ratio separates holding from sliding only in its last percent (a pulled knob holds at
  98.9 % of ``mu F_n``, creeping 0.17 mm/s, and slides at 1.2 mm/s 2 % past it), while the
  speeds differ by an order of magnitude;
- the object's geometry where it touches, as :class:`~exumi_jax.sim.sensor_model.Contact`:
  shape, radius, in-plane angle, penetration (MuJoCo's deepest point, mm; the gel's share
  ``1 - compliance`` of it for a soft object, at most 2 mm).

What MuJoCo's shapes become on the pad: a sphere is a ``sphere`` (``soft_ball`` if compliant),
a cylinder's side a ``cylinder`` along its axis, a box's or cylinder's edge a ``box_edge``, a
box corner a small ``sphere``. A face pressed flat (a box face, a cylinder's end, the table) has
no shape of its own in the sensor model: it is a wide ``sphere`` (:data:`FLAT_RADIUS_MM`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from exumi_jax.sim.physics.world import World
from exumi_jax.sim.scene import PAD_HALF
from exumi_jax.sim.sensor_model import Contact, ContactState, SensorModel, _clip

__all__ = ["PadContact", "pad_contacts", "SLIP_SPEED", "FLAT_RADIUS_MM", "PADS"]

PADS = ("left", "right")
SLIP_SPEED = 0.001  # m/s: 5x a holding grip's creep, below a grip that gives
FLAT_RADIUS_MM = 60.0  # a face pressed flat, as a wide sphere
EDGE_RADIUS_MM = 1.0  # rounding of a box's or cylinder's edge
CORNER_RADIUS_MM = 2.0
FLAT_COS = np.cos(np.deg2rad(10.0))  # a face within 10 degrees of the gel presses flat
FLAT_SIN = np.sin(np.deg2rad(10.0))  # an axis within 10 degrees of the gel's plane lies in it
MAX_PENETRATION_MM = 2.0  # the gel's depth
PATCH_RADIUS = 0.003  # m, a contact patch's radius: turning on the gel at w rad/s slides w r


@dataclass
class PadContact:
    """One pad's contact.

    Attributes:
      contacts: one :class:`Contact` per touching object geom (empty: no contact), the sensor
        model's input (``SensorModel.render(pad.contacts, rng)``).
      state: the pad's :class:`ContactState` from MuJoCo (normal, tangential, centre, slip;
        shear and twist from the sensor model's gel when one was given, else zero).
      penetration_m: deepest point, m. slip_speed: m/s. torque_nmm: about ``w``, N mm.
      points: MuJoCo contact points on the pad.
    """

    contacts: list[Contact] = field(default_factory=list)
    state: ContactState = field(default_factory=ContactState)
    penetration_m: float = 0.0
    slip_speed: float = 0.0
    torque_nmm: float = 0.0
    points: int = 0


_G = mujoco.mjtGeom
_SPHERE, _CYLINDER, _BOX = int(_G.mjGEOM_SPHERE), int(_G.mjGEOM_CYLINDER), int(_G.mjGEOM_BOX)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` over the last axis of ``(..., 3)`` float64 arrays, C-ordered (the products
    feed BLAS calls, whose rounding follows the memory order); ``np.cross`` costs 2x more."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    x = a1 * b2 - a2 * b1
    out = np.empty(x.shape + (3,))
    out[..., 0] = x
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def _moment(points: list, about: list, forces: list, spins: list) -> np.ndarray:
    """``(_cross(points - about, forces) + spins).sum(0)`` (3,) of ``n`` points (lists of
    ``(3,)`` rows, ``about`` one row), element by element in floats: the same roundings (the
    column sums from 0.0, row by row, as NumPy's) without ~20 small-array calls."""
    x0, x1, x2 = about
    s0 = s1 = s2 = 0.0
    for (p0, p1, p2), (f0, f1, f2), (t0, t1, t2) in zip(points, forces, spins, strict=True):
        d0, d1, d2 = p0 - x0, p1 - x1, p2 - x2
        s0 += (d1 * f2 - d2 * f1) + t0
        s1 += (d2 * f0 - d0 * f2) + t1
        s2 += (d0 * f1 - d1 * f0) + t2
    return np.array([s0, s1, s2])


def _vel(m, d, geom: int, points: list) -> tuple[np.ndarray, list]:
    """:func:`_velocity` with the points' velocities as rows of floats (the same roundings)."""
    vel = np.zeros(6)  # (angular, linear) at the geom's centre
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_GEOM, geom, vel, 0)
    w0, w1, w2, v0, v1, v2 = vel.tolist()
    x0, x1, x2 = d.geom_xpos[geom].tolist()
    rows = []
    for p0, p1, p2 in points:
        d0, d1, d2 = p0 - x0, p1 - x1, p2 - x2
        rows.append((v0 + (w1 * d2 - w2 * d1), v1 + (w2 * d0 - w0 * d2), v2 + (w0 * d1 - w1 * d0)))
    return vel[:3], rows


def _velocity(m, d, geom: int, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Geom ``geom``'s ``(angular (3,) rad/s, velocity (n, 3) m/s at points (n, 3))``, world."""
    vel = np.zeros(6)  # (angular, linear) at the geom's centre
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_GEOM, geom, vel, 0)
    return vel[:3], vel[3:] + _cross(vel[:3], points - d.geom_xpos[geom])


def _line_angle(direction: np.ndarray) -> float:
    """In-plane angle (rad, in ``[-pi/2, pi/2)``) of an undirected line along ``(u, v, w)``."""
    a = float(np.arctan2(direction[1], direction[0]))
    return (a + np.pi / 2) % np.pi - np.pi / 2


def _shape(m, d, geom: int, rot: np.ndarray, compliance: float) -> tuple[str, float, float]:
    """``(shape, radius_mm, angle_rad)`` of object geom ``geom`` on a pad with axes ``rot``."""
    gtype = int(m.geom_type[geom])
    if gtype == _SPHERE:
        return ("soft_ball" if compliance > 0 else "sphere"), m.geom_size[geom, 0] * 1e3, 0.0
    if gtype != _CYLINDER and gtype != _BOX:
        return "sphere", FLAT_RADIUS_MM, 0.0  # the table (a plane)
    axes = rot.T @ d.geom_xmat[geom].reshape(3, 3)  # the geom's axes in (u, v, w), columns
    if gtype == _CYLINDER:
        a = axes[:, 2]
        if abs(a[2]) < 0.5:  # the side: a line along the axis
            return "cylinder", m.geom_size[geom, 0] * 1e3, _line_angle(a)
        if abs(a[2]) > FLAT_COS:  # an end face
            return "sphere", FLAT_RADIUS_MM, 0.0
        # the rim: an edge across the axis' projection
        return "box_edge", EDGE_RADIUS_MM, _line_angle(np.array([-a[1], a[0]]))
    tilt = np.abs(axes[2])
    k = int(np.argmax(tilt))
    if abs(axes[2, k]) > FLAT_COS:
        return "sphere", FLAT_RADIUS_MM, 0.0
    flat = tilt < FLAT_SIN  # axes lying in the gel's plane
    if flat.any():  # an edge along that axis
        e = axes[:, int(np.argmax(flat))]
        return "box_edge", EDGE_RADIUS_MM, _line_angle(e)
    return "sphere", CORNER_RADIUS_MM, 0.0


def pad_contacts(
    world: World, models: tuple[SensorModel, SensorModel] | None = None
) -> tuple[PadContact, PadContact]:
    """``(left, right)`` pads' contacts from MuJoCo's current state.

    ``models``: the two pads' sensor models; with them the centre is normalised to their image
    extent and the state's shear and twist are the gel's response to MuJoCo's loads
    (``SensorModel.solve``); without, the pad's physical size (:data:`PAD_HALF`) and zero.
    """
    m, d = world.model, world.data
    pads = world.pad_geoms
    hits: list[list[list]] = [[[] for _ in range(6)], [[] for _ in range(6)]]
    ncon = d.ncon
    if ncon:
        con = d.contact
        pairs = con.geom[:ncon].tolist()  # geom ids: only the pads' contacts are read one by one
        frames, positions, dists = con.frame, con.pos, con.dist
        left, right = pads
        f6 = np.zeros(6)
        for i, (g1, g2) in enumerate(pairs):
            if g1 != left and g1 != right and g2 != left and g2 != right:
                continue
            mujoco.mj_contactForce(m, d, i, f6)
            frame = frames[i].reshape(3, 3)  # rows: normal (geom1 -> geom2), two tangents
            on_geom2 = f6[:3] @ frame
            for k, pad in enumerate(pads):
                if pad != g1 and pad != g2:
                    continue
                # the load the object puts on the pad: the reaction of the pad's push on it
                sign = -1.0 if pad == g1 else 1.0
                spin = sign * f6[3] * frame[0]  # torsional friction, about the normal
                h = hits[k]
                h[0].append(g2 if pad == g1 else g1)
                h[1].append(positions[i].tolist())
                h[2].append((sign * on_geom2).tolist())
                h[3].append(spin.tolist())
                h[4].append(-dists[i])
                h[5].append(f6[0])
    out = []
    for k in range(2):
        model = models[k] if models is not None else None
        out.append(_pad(m, d, world, k, hits[k], model))
    return out[0], out[1]


def _pad(m, d, world: World, k: int, hits: list[list], model: SensorModel | None) -> PadContact:
    """Pad ``k``'s contact from its hits: per point, the object geom, position (3,) m, load on
    the gel (3,) N and torsional load (3,) N m (world), depth m and MuJoCo's normal force N."""
    geom_list = hits[0]
    n = len(geom_list)
    if not n:
        return PadContact()
    forces = np.array(hits[2])
    site = world.pad_sites[k]
    rot = d.site_xmat[site].reshape(3, 3).copy()  # columns u, v, w
    local_force = forces.sum(0) @ rot  # (F_u, F_v, F_w)
    if local_force[2] <= 0:  # points that press nothing into the gel: no contact, no imprint
        return PadContact()
    origin = d.site_xpos[site].copy()
    pos = np.array(hits[1])
    spins = np.array(hits[3])
    depths = np.array(hits[4])
    fn = np.array([max(f, 0.0) for f in hits[5]])
    total = fn.sum()
    weight = fn / total if total > 0 else np.full(n, 1.0 / n)
    centre = weight @ pos
    normal = rot[:, 2]
    rows = (hits[1], hits[2], hits[3])  # points, loads, torsional loads: lists of (3,) rows
    # about w: the points' forces about the centre and their torsional friction
    torque = float(_moment(rows[0], centre.tolist(), rows[1], rows[2]) @ normal) * 1e3
    touching = list(dict.fromkeys(geom_list))  # each touching geom once, in order
    if len(touching) == 1:  # one geom (the common case): its points are all the points
        masks = [None]
        pad_spin, pad_rows = _vel(m, d, world.pad_geoms[k], rows[0])
        w, obj_rows = _vel(m, d, touching[0], rows[0])
        pairs = zip(obj_rows, pad_rows, strict=True)
        # the object's velocity relative to the pad's, at each point
        rel = np.array([(o0 - p0, o1 - p1, o2 - p2) for (o0, o1, o2), (p0, p1, p2) in pairs])
        spin = np.full(n, -float(pad_spin @ normal) + float(w @ normal))
    else:
        pad_spin, pad_vel = _velocity(m, d, world.pad_geoms[k], pos)
        rel, spin = -pad_vel, np.full(n, -float(pad_spin @ normal))
        geoms = np.array(geom_list)
        masks = [geoms == geom for geom in touching]
        for geom, mine in zip(touching, masks, strict=True):
            w, v = _velocity(m, d, geom, pos[mine])
            rel[mine] += v
            spin[mine] += w @ normal
    # sliding over the gel, and turning on it (felt over the contact patch's radius)
    off = rel - (rel @ normal)[:, None] * normal
    sliding = np.sqrt(np.add.reduce(off * off, axis=1))  # np.linalg.norm's arithmetic
    slip_speed = float(weight @ np.hypot(sliding, spin * PATCH_RADIUS))
    in_plane = rot[:, :2]
    uv_mm = (centre - origin) @ in_plane * 1e3
    half = model.half_extent if model is not None else (PAD_HALF[0] * 1e3, PAD_HALF[1] * 1e3)
    center_uv = (
        float(_clip(uv_mm[0] / (2 * half[0]) + 0.5, 0.0, 1.0)),
        float(_clip(uv_mm[1] / (2 * half[1]) + 0.5, 0.0, 1.0)),
    )
    deepest = float(depths.max())
    objects = world.geom_object
    contacts = []
    for geom, mine in zip(touching, masks, strict=True):
        if mine is None:
            g_weight, g_pos, g_forces, g_spins = weight, pos, forces, spins
            g_force, depth = local_force, deepest * 1e3
        else:
            g_weight, g_pos, g_forces, g_spins = weight[mine], pos[mine], forces[mine], spins[mine]
            g_force, depth = g_forces.sum(0) @ rot, float(depths[mine].max()) * 1e3
        c_w = g_weight / max(g_weight.sum(), 1e-12)
        g_world = c_w @ g_pos
        g_centre = (g_world - origin) @ in_plane * 1e3
        if mine is None:
            g_moment = _moment(rows[0], g_world.tolist(), rows[1], rows[2])
        else:
            g_moment = (_cross(g_pos - g_world, g_forces) + g_spins).sum(0)
        g_torque = float(g_moment @ normal) * 1e3
        o = objects.get(geom)
        comp = o.compliance if o is not None else 0.0
        shape, radius, angle = _shape(m, d, geom, rot, comp)
        contacts.append(
            Contact(
                shape=shape,
                center_mm=(float(g_centre[0]), float(g_centre[1])),
                penetration_mm=float(min(depth * (1.0 - comp), MAX_PENETRATION_MM)),
                radius_mm=float(radius),
                angle_rad=angle,
                compliance=comp,
                tangential_n=(float(g_force[0]), float(g_force[1])),
                torque_nmm=g_torque,
            )
        )
    shear, twist = (0.0, 0.0), 0.0
    if model is not None:
        gel = model.solve(max(contacts, key=lambda c: c.penetration_mm))[1]
        shear, twist = gel.shear_mm, gel.twist_rad
    state = ContactState(
        normal_n=float(local_force[2]),
        tangential_n=(float(local_force[0]), float(local_force[1])),
        center_uv=center_uv,
        slip=slip_speed > SLIP_SPEED,
        shear_mm=shear,
        twist_rad=twist,
    )
    return PadContact(
        contacts=contacts,
        state=state,
        penetration_m=deepest,
        slip_speed=slip_speed,
        torque_nmm=torque,
        points=n,
    )
