"""The MuJoCo world as the projective wrist camera draws it (:class:`~exumi_jax.sim.scene.WristCamera`).

The wrist camera has two renderers: MuJoCo's own (``World.camera``, OpenGL) and the projective
one of :mod:`exumi_jax.sim.scene` (OpenCV: the table through a homography, objects as their
bounding prisms or discs, the fingers at the commanded width), which costs a third of MuJoCo's
at 32 px on this project's CPUs and the same at 224 px (``benchmarks/physics_world.py``).
:func:`drawn` turns the world's objects, where MuJoCo has them now, into what the projective
one draws: per catalogue object its main part (a box, a cylinder, a ball, a knob, a cap) and
its fixtures (a drawer's tray, a bottle). Which parts and where their poses are in MuJoCo's
arrays is looked up once per scene; each frame reads only the poses.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import mujoco
import numpy as np

from exumi_jax.sim.physics.objects import BOTTLE, NECK, TRAY, ObjectSpec
from exumi_jax.sim.physics.scene import SceneSpec
from exumi_jax.sim.physics.world import World
from exumi_jax.sim.scene import SceneObject

__all__ = ["drawn", "DRAWN_KINDS"]

# catalogue kind -> the projective camera's kind (a disc for balls, a prism for the rest)
DRAWN_KINDS = {"box": "box_edge", "cylinder": "cylinder", "cylinder_lying": "cylinder",
               "sphere": "sphere", "knob": "cylinder", "cap": "cylinder"}  # fmt: skip

Drawn = tuple[SceneObject, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class _Part:
    """One drawn part and where MuJoCo keeps its pose: the geom ``colour_geom``'s colour, the
    geom ``pos_geom``'s position, the rotation of the geom (or, ``rot_of_body``, the body)
    ``rot_id``."""

    kind: str
    extent: tuple[float, float, float]
    colour_geom: int
    pos_geom: int
    rot_id: int
    rot_of_body: bool = False


def _parts(world: World, o: ObjectSpec) -> list[_Part]:
    m = world.model
    gid = m.geom(o.name).id
    s = o.size
    if o.kind == "box":
        return [_Part("box_edge", s, gid, gid, gid)]
    if o.kind == "sphere":
        return [_Part("soft_ball" if o.compliance > 0 else "sphere", (s[0],) * 3, gid, gid, gid)]
    if o.kind == "cylinder_lying":  # drawn in its body's frame: the axis along x, the top up
        return [_Part("cylinder", (s[1], s[0], s[0]), gid, gid, m.body(o.name).id, True)]
    main = _Part("cylinder", (s[0], s[0], s[1]), gid, gid, gid)
    if o.kind == "knob":
        tray = m.geom(f"{o.name}_tray").id
        return [_Part("box_edge", TRAY, tray, tray, tray), main]
    if o.kind == "cap":
        bottle, neck = m.geom(f"{o.name}_bottle").id, m.geom(f"{o.name}_neck").id
        return [
            _Part("cylinder", (BOTTLE[0], BOTTLE[0], BOTTLE[1]), bottle, bottle, bottle),
            _Part("cylinder", (0.8 * s[0], 0.8 * s[0], NECK), bottle, neck, bottle),
            main,
        ]
    if o.kind in ("cylinder",):
        return [main]
    raise ValueError(f"the projective camera does not draw a {o.kind!r}")


@dataclass(frozen=True)
class _Layout:
    """A scene's parts, their objects made once (the camera caches what it works out on each)
    for the scene ``spec`` compiled into ``model`` with the part colours ``rgba`` (bytes of
    ``model.geom_rgba[colour_geoms]``)."""

    spec: SceneSpec
    model: mujoco.MjModel
    colour_geoms: np.ndarray
    rgba: bytes
    parts: tuple[tuple[SceneObject, _Part], ...]


# per world its scene's layout; a new scene (or a task recolouring a geom) makes a new one
_LAYOUTS: weakref.WeakKeyDictionary[World, _Layout] = weakref.WeakKeyDictionary()


def _layout(world: World) -> _Layout:
    m = world.model
    layout = _LAYOUTS.get(world)
    if (
        layout is not None
        and layout.spec is world.spec
        and layout.model is m
        and m.geom_rgba[layout.colour_geoms].tobytes() == layout.rgba
    ):
        return layout
    parts = [p for o in world.spec.objects for p in _parts(world, o)]
    if not parts:
        raise ValueError("the world has no object to draw")
    objects = []
    for p in parts:
        colour = tuple(int(round(255 * c)) for c in m.geom_rgba[p.colour_geom][:3])
        objects.append((SceneObject(p.kind, np.asarray(p.extent, np.float64), colour), p))
    colour_geoms = np.array([p.colour_geom for p in parts])
    layout = _Layout(
        world.spec, m, colour_geoms, m.geom_rgba[colour_geoms].tobytes(), tuple(objects)
    )
    _LAYOUTS[world] = layout
    return layout


def drawn(world: World) -> tuple[Drawn, tuple[Drawn, ...]]:
    """``(main, extras)`` for ``WristCamera.render(..., obj, obj_pos, obj_rot, extras=extras)``:
    the last object's last part is ``main`` (drawn on top), everything else, in the world's
    order, the ``extras``. Each is ``(SceneObject, pos (3,) m, rot (3, 3))``, world frame."""
    d = world.data
    out = []
    for obj, p in _layout(world).parts:
        rot = (d.xmat if p.rot_of_body else d.geom_xmat)[p.rot_id]
        out.append((obj, d.geom_xpos[p.pos_geom].copy(), rot.reshape(3, 3).copy()))
    return out[-1], tuple(out[:-1])
