"""The MuJoCo world as the projective wrist camera draws it (:class:`~exumi_jax.sim.scene.WristCamera`).

The wrist camera has two renderers: MuJoCo's own (``World.camera``, OpenGL) and the projective
one of :mod:`exumi_jax.sim.scene` (OpenCV: the table through a homography, objects as their
bounding prisms or discs, the fingers at the commanded width), which costs a third of MuJoCo's
at 32 px on this project's CPUs and the same at 224 px (``benchmarks/physics_world.py``).
:func:`drawn` turns the world's objects, where MuJoCo has them now, into what the projective
one draws: per catalogue object its main part (a box, a cylinder, a ball, a knob, a cap) and
its fixtures (a drawer's tray, a bottle).
"""

from __future__ import annotations

import numpy as np

from exumi_jax.sim.physics.objects import BOTTLE, NECK, TRAY, ObjectSpec
from exumi_jax.sim.physics.world import World
from exumi_jax.sim.scene import SceneObject

__all__ = ["drawn", "DRAWN_KINDS"]

# catalogue kind -> the projective camera's kind (a disc for balls, a prism for the rest)
DRAWN_KINDS = {"box": "box_edge", "cylinder": "cylinder", "cylinder_lying": "cylinder",
               "sphere": "sphere", "knob": "cylinder", "cap": "cylinder"}  # fmt: skip

Drawn = tuple[SceneObject, np.ndarray, np.ndarray]


def _part(kind: str, extent, rgba, pos: np.ndarray, rot: np.ndarray) -> Drawn:
    colour = tuple(int(round(255 * c)) for c in rgba[:3])
    return SceneObject(kind=kind, extent=np.asarray(extent, np.float64), colour=colour), pos, rot


def _parts(world: World, o: ObjectSpec) -> list[Drawn]:
    d = world.data
    geom = d.geom(o.name)
    pos, rot = geom.xpos.copy(), geom.xmat.reshape(3, 3).copy()
    rgba = world.model.geom_rgba[world.model.geom(o.name).id]
    s = o.size
    if o.kind == "box":
        return [_part("box_edge", s, rgba, pos, rot)]
    if o.kind == "sphere":
        return [_part("soft_ball" if o.compliance > 0 else "sphere", (s[0],) * 3, rgba, pos, rot)]
    if o.kind == "cylinder_lying":  # drawn in its body's frame: the axis along x, the top up
        body = d.body(o.name)
        return [_part("cylinder", (s[1], s[0], s[0]), rgba, pos, body.xmat.reshape(3, 3).copy())]
    main = _part("cylinder", (s[0], s[0], s[1]), rgba, pos, rot)
    if o.kind == "knob":
        tray = d.geom(f"{o.name}_tray")
        trgba = world.model.geom_rgba[world.model.geom(f"{o.name}_tray").id]
        return [_part("box_edge", TRAY, trgba, tray.xpos.copy(), tray.xmat.reshape(3, 3).copy()),
                main]  # fmt: skip
    if o.kind == "cap":
        bottle = d.geom(f"{o.name}_bottle")
        brgba = world.model.geom_rgba[world.model.geom(f"{o.name}_bottle").id]
        brot = bottle.xmat.reshape(3, 3).copy()
        neck = d.geom(f"{o.name}_neck").xpos.copy()
        return [
            _part("cylinder", (BOTTLE[0], BOTTLE[0], BOTTLE[1]), brgba, bottle.xpos.copy(), brot),
            _part("cylinder", (0.8 * s[0], 0.8 * s[0], NECK), brgba, neck, brot),
            main,
        ]
    if o.kind in ("cylinder",):
        return [main]
    raise ValueError(f"the projective camera does not draw a {o.kind!r}")


def drawn(world: World) -> tuple[Drawn, tuple[Drawn, ...]]:
    """``(main, extras)`` for ``WristCamera.render(..., obj, obj_pos, obj_rot, extras=extras)``:
    the last object's last part is ``main`` (drawn on top), everything else, in the world's
    order, the ``extras``. Each is ``(SceneObject, pos (3,) m, rot (3, 3))``, world frame."""
    parts = [p for o in world.spec.objects for p in _parts(world, o)]
    if not parts:
        raise ValueError("the world has no object to draw")
    return parts[-1], tuple(parts[:-1])
