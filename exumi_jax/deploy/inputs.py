"""What the runtime accepts: each input checked against the artifact's spec (shape, dtype) and
its values against plausible ranges, and the exported program that is called with them."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import jax
import numpy as np

from exumi_jax.deploy.manifest import (
    FUNCTION,
    PARAMS,
    RAW_TACTILE,
    ArtifactError,
    ObservationError,
)

# Plausible ranges of the float observations (docs/design.md, "Data contracts"): a value
# outside is a sensor, driver or unit fault (mm for m, degrees for rad), and the model, trained
# on values inside, would plan from it unchecked. Integer images (uint8) need no range.
POSITION_LIMIT_M = 10.0
"""Largest ``|coordinate|`` (m) of ``robot0_eef_pos``, the TCP in the task frame."""
WIDTH_RANGE_M = (-0.005, 0.5)
"""``robot0_gripper_width`` (m): closed to wide open; a few mm below 0 are a gripper's
calibration offset, not a fault."""
ROTVEC_NORM_LIMIT_RAD = 2 * math.pi + 1e-3
"""Largest norm (rad) of ``robot0_eef_rot_axis_angle``: every rotation has a rotation vector
of norm at most ``pi``, some drivers report up to a full turn; the margin is float32 rounding."""
IMAGE_RANGE = (0.0, 1.0)
"""A float image's values (``camera0_rgb``, ``tactile_combined`` and the raw tactile frames
given as floats): the model's own scale, ``uint8 / 255``."""
IMAGE_KEYS = ("camera0_rgb", "tactile_combined", *RAW_TACTILE)


def _at(index: tuple) -> str:
    return "[" + ", ".join(str(int(i)) for i in index) + "]"


def _num(x: float) -> str:
    return f"{float(x):.6g}"


def check_values(name: str, arr: np.ndarray, where: str) -> None:
    """Raise :class:`ObservationError` unless the float array ``arr`` of input ``name`` is
    finite and within its plausible range (:data:`POSITION_LIMIT_M`, :data:`WIDTH_RANGE_M`,
    :data:`ROTVEC_NORM_LIMIT_RAD`, :data:`IMAGE_RANGE`; other keys: finite only). The message
    names the key, the index of the first bad element and its value."""
    bad = ~np.isfinite(arr)
    if bad.any():
        i = tuple(np.argwhere(bad)[0])
        raise ObservationError(f"{where}: input {name!r}{_at(i)} = {arr[i]} is not finite")

    def outside(lo: float, hi: float, unit: str, limit: str) -> None:
        out = (arr < lo) | (arr > hi)
        if out.any():
            i = tuple(np.argwhere(out)[0])
            raise ObservationError(
                f"{where}: input {name!r}{_at(i)} = {_num(arr[i])}{unit} is outside "
                f"[{_num(lo)}, {_num(hi)}]{unit} (deploy.{limit}); a sensor or unit fault"
            )

    if name == "robot0_eef_pos":
        outside(-POSITION_LIMIT_M, POSITION_LIMIT_M, " m", "POSITION_LIMIT_M")
    elif name == "robot0_gripper_width":
        outside(*WIDTH_RANGE_M, " m", "WIDTH_RANGE_M")
    elif name == "robot0_eef_rot_axis_angle":
        norm = np.linalg.norm(arr.astype(np.float64), axis=-1)
        if (norm > ROTVEC_NORM_LIMIT_RAD).any():
            i = tuple(np.argwhere(norm > ROTVEC_NORM_LIMIT_RAD)[0])
            row = ", ".join(_num(v) for v in arr[i])
            raise ObservationError(
                f"{where}: input {name!r}{_at(i)} = [{row}] has norm {_num(norm[i])} rad > "
                f"{_num(ROTVEC_NORM_LIMIT_RAD)} (deploy.ROTVEC_NORM_LIMIT_RAD); a sensor or unit "
                "fault (degrees?)"
            )
    elif name in IMAGE_KEYS:
        outside(*IMAGE_RANGE, "", "IMAGE_RANGE")


def check_inputs(
    spec: dict[str, dict], inputs: dict[str, Any], where: str, batch: int | None = None
) -> dict[str, np.ndarray]:
    """``inputs`` as numpy arrays, checked against ``spec`` (``-1`` = any size, the same batch
    for every key). Raises ``KeyError`` for a missing key, ``TypeError`` for a wrong dtype,
    ``ValueError`` for a wrong shape and :class:`ObservationError` for a non-finite or
    implausible float value (:func:`check_values`), each naming the key."""
    out = {}
    for name, s in spec.items():
        if name not in inputs:
            raise KeyError(f"{where}: missing input {name!r} (needs {sorted(spec)})")
        arr = np.asarray(inputs[name])
        want = np.dtype(s["dtype"])
        floating = np.issubdtype(want, np.floating) and np.issubdtype(arr.dtype, np.floating)
        if arr.dtype != want and not floating:
            raise TypeError(f"{where}: input {name!r} has dtype {arr.dtype}, expected {want}")
        shape = list(s["shape"])
        ok = arr.ndim == len(shape) and all(
            w in (-1, a) for w, a in zip(shape, arr.shape, strict=False)
        )
        if ok and batch is not None and arr.shape[0] != batch:
            ok = False
        if not ok:
            b = "" if batch is None else f" (batch {batch})"
            raise ValueError(
                f"{where}: input {name!r} has shape {list(arr.shape)}, expected {shape}{b}"
            )
        batch = arr.shape[0]
        if floating:
            check_values(name, arr, where)
        out[name] = arr if floating else arr.astype(want, copy=False)  # floats keep their precision
    return out


def _param_count(exported: jax.export.Exported) -> int:
    """How many parameter arrays the program takes: the leaves of its first argument (the
    flat parameter list of ``program(param_leaves, *inputs)``)."""
    args = exported.in_tree.children()[0]
    return args.children()[0].num_leaves


class _Program:
    """The deserialized function and its parameters: ``call(*inputs)``. The parameters are
    checked at load against what the program was exported for (count, shapes, dtypes) and for
    non-finite values, so a broken ``params.npz`` fails here, naming the array, not inside
    jax at the first call."""

    def __init__(self, root: Path, manifest: dict):
        try:
            self.exported = jax.export.deserialize(bytearray((root / FUNCTION).read_bytes()))
            count = _param_count(self.exported)
        except Exception as err:  # jax raises many internal types here: one line for all
            raise ArtifactError(
                f"{root / FUNCTION}: not a jax.export program of this jax ({jax.__version__}): "
                f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"
            ) from err
        self.params = self._load_params(root / PARAMS, manifest, count)
        self.batch = manifest["batch"]  # -1: symbolic
        self._call = jax.jit(self.exported.call)

    def _load_params(self, path: Path, manifest: dict, count: int) -> list[jax.Array]:
        info = manifest.get("parameters")
        names = info.get("names", []) if isinstance(info, dict) else []  # for the messages only
        expected = [f"p{i:04d}" for i in range(count)]
        with np.load(path) as z:
            if sorted(z.files) != expected:
                extra = sorted(set(z.files) - set(expected))
                missing = sorted(set(expected) - set(z.files))
                raise ArtifactError(
                    f"{path}: {len(z.files)} arrays, the program takes {count} "
                    f"(p0000 .. p{count - 1:04d}; missing {missing[:3]}, extra {extra[:3]})"
                )
            arrays = [z[k] for k in expected]
        for i, (arr, aval) in enumerate(zip(arrays, self.exported.in_avals, strict=False)):
            label = f"p{i:04d}" + (f" ({names[i]})" if i < len(names) else "")
            want = [int(d) for d in aval.shape]
            if list(arr.shape) != want or arr.dtype != aval.dtype:
                raise ArtifactError(
                    f"{path}: {label} has shape {list(arr.shape)} {arr.dtype}, the program "
                    f"expects {want} {aval.dtype}"
                )
            if np.issubdtype(arr.dtype, np.inexact) and not np.isfinite(arr).all():
                n = int(np.size(arr) - np.isfinite(arr).sum())
                raise ArtifactError(
                    f"{path}: {label} has {n} non-finite values (nan or inf); the weights "
                    "are broken, export a healthy checkpoint"
                )
        return [jax.numpy.asarray(a) for a in arrays]

    def __call__(self, *args):
        return self._call(self.params, *args)
