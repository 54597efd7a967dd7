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
from exumi_jax.sim.sensor_model import Contact, ContactState, SensorModel

__all__ = ["PadContact", "pad_contacts", "SLIP_SPEED", "FLAT_RADIUS_MM", "PADS"]

PADS = ("left", "right")
SLIP_SPEED = 0.001  # m/s: 5x a holding grip's creep, below a grip that gives
FLAT_RADIUS_MM = 60.0  # a face pressed flat, as a wide sphere
EDGE_RADIUS_MM = 1.0  # rounding of a box's or cylinder's edge
CORNER_RADIUS_MM = 2.0
FLAT_COS = np.cos(np.deg2rad(10.0))  # a face within 10 degrees of the gel presses flat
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


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` over the last axis of ``(..., 3)`` arrays (``np.cross`` costs 10x more here)."""
    return np.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        axis=-1,
    )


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
    gtype = m.geom_type[geom]
    size = m.geom_size[geom]
    axes = rot.T @ d.geom_xmat[geom].reshape(3, 3)  # the geom's axes in (u, v, w), columns
    if gtype == mujoco.mjtGeom.mjGEOM_SPHERE:
        return ("soft_ball" if compliance > 0 else "sphere"), size[0] * 1e3, 0.0
    if gtype == mujoco.mjtGeom.mjGEOM_CYLINDER:
        a = axes[:, 2]
        if abs(a[2]) < 0.5:  # the side: a line along the axis
            return "cylinder", size[0] * 1e3, _line_angle(a)
        if abs(a[2]) > FLAT_COS:  # an end face
            return "sphere", FLAT_RADIUS_MM, 0.0
        # the rim: an edge across the axis' projection
        return "box_edge", EDGE_RADIUS_MM, _line_angle(np.array([-a[1], a[0]]))
    if gtype == mujoco.mjtGeom.mjGEOM_BOX:
        k = int(np.argmax(np.abs(axes[2])))
        if abs(axes[2, k]) > FLAT_COS:
            return "sphere", FLAT_RADIUS_MM, 0.0
        flat = np.abs(axes[2]) < np.sin(np.deg2rad(10.0))  # axes lying in the gel's plane
        if flat.any():  # an edge along that axis
            e = axes[:, int(np.argmax(flat))]
            return "box_edge", EDGE_RADIUS_MM, _line_angle(e)
        return "sphere", CORNER_RADIUS_MM, 0.0
    return "sphere", FLAT_RADIUS_MM, 0.0  # the table (a plane)


def pad_contacts(
    world: World, models: tuple[SensorModel, SensorModel] | None = None
) -> tuple[PadContact, PadContact]:
    """``(left, right)`` pads' contacts from MuJoCo's current state.

    ``models``: the two pads' sensor models; with them the centre is normalised to their image
    extent and the state's shear and twist are the gel's response to MuJoCo's loads
    (``SensorModel.solve``); without, the pad's physical size (:data:`PAD_HALF`) and zero.
    """
    m, d = world.model, world.data
    compliance = {g: o.compliance for g, o in world.geom_object.items()}
    pads = [m.geom(f"pad_{s}").id for s in PADS]
    hits: list[list[tuple]] = [[], []]
    f6 = np.zeros(6)
    con = d.contact
    pairs = con.geom[: d.ncon]  # (ncon, 2) geom ids: only the pads' contacts are read one by one
    for i in np.flatnonzero(np.isin(pairs, pads).any(axis=1)).tolist():
        g1, g2 = int(pairs[i, 0]), int(pairs[i, 1])
        mujoco.mj_contactForce(m, d, i, f6)
        frame = con.frame[i].reshape(3, 3)  # rows: normal (geom1 -> geom2), two tangents
        on_geom2 = f6[:3] @ frame
        for k, pad in enumerate(pads):
            if pad not in (g1, g2):
                continue
            other = g2 if pad == g1 else g1
            # the load the object puts on the pad: the reaction of the pad's push on it
            sign = -1.0 if pad == g1 else 1.0
            spin = sign * f6[3] * frame[0]  # torsional friction, about the normal
            hits[k].append((other, con.pos[i].copy(), sign * on_geom2, spin, -con.dist[i], f6[0]))
    out = []
    for k, side in enumerate(PADS):
        model = models[k] if models is not None else None
        out.append(_pad(m, d, side, pads[k], hits[k], compliance, model))
    return out[0], out[1]


def _pad(m, d, side, pad_geom, hits, compliance, model: SensorModel | None) -> PadContact:
    if not hits:
        return PadContact()
    site = d.site(f"pad_{side}")
    origin, rot = site.xpos.copy(), site.xmat.reshape(3, 3).copy()  # columns u, v, w
    pos = np.array([h[1] for h in hits])
    forces = np.array([h[2] for h in hits])
    spins = np.array([h[3] for h in hits])
    depths = np.array([h[4] for h in hits])
    fn = np.array([max(h[5], 0.0) for h in hits])
    weight = fn / fn.sum() if fn.sum() > 0 else np.full(len(hits), 1.0 / len(hits))
    centre = weight @ pos
    local_force = forces.sum(0) @ rot  # (F_u, F_v, F_w)
    if local_force[2] <= 0:  # points that press nothing into the gel: no contact, no imprint
        return PadContact()
    # about w: the points' forces about the centre and their torsional friction
    torque = float((_cross(pos - centre, forces) + spins).sum(0) @ rot[:, 2]) * 1e3
    normal = rot[:, 2]
    geoms = np.array([h[0] for h in hits])
    pad_spin, pad_vel = _velocity(m, d, pad_geom, pos)
    rel, spin = -pad_vel, np.full(len(hits), -float(pad_spin @ normal))
    for geom in np.unique(geoms):
        mine = geoms == geom
        w, v = _velocity(m, d, int(geom), pos[mine])
        rel[mine] += v
        spin[mine] += w @ normal
    # sliding over the gel, and turning on it (felt over the contact patch's radius)
    sliding = np.linalg.norm(rel - np.outer(rel @ normal, normal), axis=1)
    slip_speed = float(weight @ np.hypot(sliding, spin * PATCH_RADIUS))
    uv_mm = (centre - origin) @ rot[:, :2] * 1e3
    half = model.half_extent if model is not None else (PAD_HALF[0] * 1e3, PAD_HALF[1] * 1e3)
    center_uv = tuple(float(np.clip(uv_mm[j] / (2 * half[j]) + 0.5, 0.0, 1.0)) for j in (0, 1))
    contacts = []
    for geom in dict.fromkeys(geoms.tolist()):  # each touching geom once, in order
        mine = geoms == geom
        c_w = weight[mine] / max(weight[mine].sum(), 1e-12)
        g_world = c_w @ pos[mine]
        g_centre = (g_world - origin) @ rot[:, :2] * 1e3
        g_force = forces[mine].sum(0) @ rot
        g_torque = float((_cross(pos[mine] - g_world, forces[mine]) + spins[mine]).sum(0) @ normal)
        g_torque *= 1e3
        comp = compliance.get(geom, 0.0)
        shape, radius, angle = _shape(m, d, geom, rot, comp)
        depth = float(depths[mine].max()) * 1e3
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
        penetration_m=float(depths.max()),
        slip_speed=slip_speed,
        torque_nmm=torque,
        points=len(hits),
    )
