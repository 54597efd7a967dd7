"""Run an exported policy or tactile encoder on the robot computer: jax, numpy and the stdlib only.

``python -m experiments.export checkpoint=RUN_DIR out=DIR`` writes an artifact directory;
this module loads it without the training stack (no flax, no Hydra, no model code; of the
package only the numpy pose helpers of :mod:`exumi_jax.geometry`)::

    from exumi_jax import deploy

    policy = deploy.load("artifacts/pull_drawer")     # a Policy or a TactileEncoder
    policy.spec        # {"camera0_rgb": {"shape": [-1, 64, 64, 3], "dtype": "uint8"}, ...}
    policy.reset(seed=0)
    action = policy(obs)   # obs: a dict of numpy arrays, batch first -> (B, 10) float32

An artifact holds (``manifest.json`` lists every file with its SHA-256):

- ``function.jaxexport``: the inference function serialized with ``jax.export`` (StableHLO,
  batch size symbolic), called with the parameters and the model's normalized inputs;
- ``params.npz``: the EMA parameters (``p0000`` ...: the function's flat parameter list);
- ``stats.json``: a policy's action and proprioception statistics (``(x - mean) / std``);
- ``tactile_calibration.npz``: both 9DTact sensors' remap tables and no-contact references, so
  raw sensor frames can be given instead of processed ones;
- ``config.json``: the run's training config; the manifest adds the observation and action
  specification (keys, shapes, dtypes, units, horizons, control rate) and the code version.

:class:`Policy` keeps the observation history and the action queue (it executes the first
``action_execute`` actions of each chunk, then re-plans), builds the model's inputs exactly as
the training samples were built (relative poses in the UMI convention, normalized), and returns
absolute, un-normalized actions: TCP position (m), rot6d (the first two rows of the rotation
matrix) and gripper width (m). :class:`TactileEncoder` maps a tactile history to the frozen
``(B, D)`` feature.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import jax
import numpy as np

from exumi_jax import geometry
from exumi_jax.geometry import pose_mats, rotvec_to_mat  # part of this module's API too

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "ArtifactError",
    "load",
    "Policy",
    "TactileEncoder",
    "TactileProcessor",
    "chunk_to_actions",
    "pose_mats",
    "rotvec_to_mat",
    "sha256_file",
]

FORMAT = "exumi-deploy"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
FUNCTION = "function.jaxexport"
PARAMS = "params.npz"
STATS = "stats.json"
CALIBRATION = "tactile_calibration.npz"
CONFIG = "config.json"
RAW_TACTILE = ("tactile_left_raw", "tactile_right_raw")


class ArtifactError(ValueError):
    """An artifact that cannot be used: corrupted, incomplete, or of another format version."""


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_manifest(root: str | Path) -> dict[str, Any]:
    """The validated manifest of the artifact ``root``: its format and version are this
    module's, and every file it lists is present with its recorded checksum."""
    root = Path(root)
    path = root / MANIFEST
    if not path.is_file():
        raise ArtifactError(f"{root}: no {MANIFEST}; not an exported artifact")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ArtifactError(f"{path}: not valid JSON ({err})") from err
    if manifest.get("format") != FORMAT:
        raise ArtifactError(f"{path}: format {manifest.get('format')!r}, expected {FORMAT!r}")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise ArtifactError(
            f"{path}: format version {version}, this exumi_jax.deploy reads version "
            f"{FORMAT_VERSION}; re-export the run with this version (python -m experiments.export)"
        )
    for name, entry in manifest["files"].items():
        f = root / name
        if not f.is_file():
            raise ArtifactError(f"{root}: {name} is listed in the manifest but missing")
        if sha256_file(f) != entry["sha256"]:
            raise ArtifactError(
                f"{f}: checksum mismatch (the file was changed or corrupted after export)"
            )
    return manifest


def load(root: str | Path) -> Policy | TactileEncoder:
    """The artifact in ``root``, as its manifest names it (``kind``: policy | tactile_encoder)."""
    manifest = read_manifest(root)
    kinds = {"policy": Policy, "tactile_encoder": TactileEncoder}
    if manifest["kind"] not in kinds:
        raise ArtifactError(f"{root}: unknown artifact kind {manifest['kind']!r}")
    return kinds[manifest["kind"]](Path(root), manifest)


# ------------------------------------------------------------------------ inputs
def check_inputs(
    spec: dict[str, dict], inputs: dict[str, Any], where: str, batch: int | None = None
) -> dict[str, np.ndarray]:
    """``inputs`` as numpy arrays, checked against ``spec`` (``-1`` = any size, the same batch
    for every key). Raises ``KeyError`` for a missing key, ``TypeError`` for a wrong dtype and
    ``ValueError`` for a wrong shape, each naming the key."""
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
        out[name] = arr if floating else arr.astype(want, copy=False)  # floats keep their precision
    return out


class _Program:
    """The deserialized function and its parameters: ``call(*inputs)``."""

    def __init__(self, root: Path, manifest: dict):
        self.exported = jax.export.deserialize(bytearray((root / FUNCTION).read_bytes()))
        with np.load(root / PARAMS) as z:
            self.params = [jax.numpy.asarray(z[f"p{i:04d}"]) for i in range(len(z.files))]
        self.batch = manifest["batch"]  # -1: symbolic
        self._call = jax.jit(self.exported.call)

    def __call__(self, *args):
        return self._call(self.params, *args)


# ------------------------------------------------------------------------ raw 9DTact frames
def bgr_to_gray(img: np.ndarray) -> np.ndarray:
    """``(..., 3)`` uint8 BGR -> ``(...)`` uint8 grey, OpenCV's fixed-point BT.601 weights
    (``cv2.COLOR_BGR2GRAY`` exactly)."""
    x = img.astype(np.int32)
    return ((x[..., 0] * 1868 + x[..., 1] * 9617 + x[..., 2] * 4899 + 8192) >> 14).astype(np.uint8)


def area_weights(src: int, dst: int) -> np.ndarray:
    """``(dst, src)`` weights of OpenCV's ``INTER_AREA`` downscaling along one axis: each output
    pixel averages the input pixels its footprint covers, partial ones by the covered share."""
    scale = src / dst
    w = np.zeros((dst, src))
    for d in range(dst):
        f1, f2 = d * scale, (d + 1) * scale
        cell = min(scale, src - f1)
        s1, s2 = int(np.ceil(f1)), min(int(np.floor(f2)), src - 1)
        if s1 - f1 > 1e-3:
            w[d, s1 - 1] = (s1 - f1) / cell
        w[d, s1:s2] = 1.0 / cell
        if f2 - s2 > 1e-3:
            w[d, s2] = min(f2 - s2, 1.0) / cell
    return w


class TactileProcessor:
    """Raw 9DTact camera frames of both pads -> the processed ``tactile_combined`` frame, as the
    dataset pipeline makes it: rectify by the remap tables, crop around the calibrated centre,
    grey, the 3-channel representation against the no-contact reference, each pad area-resized
    to ``(R, R / 2)``, left | right. ``__call__(left, right)``: ``(..., 480, 640, 3)`` uint8 BGR
    each -> ``(..., R, R, 3)`` uint8."""

    def __init__(self, root: Path, info: dict):
        self.info = info
        with np.load(root / CALIBRATION) as z:
            maps = {
                s: (z[f"{s}_row"], z[f"{s}_col"], z[f"{s}_ref_gray"]) for s in ("left", "right")
            }
        self.scale = float(info["scale"])
        self.raw_shape = tuple(info["raw_shape"])
        h, w = self.crop = tuple(info["crop_shape"])
        # rectify + crop as one gather of flat pixel indices into the raw frame
        self.index, self.ref = {}, {}
        for side, (row, col, ref) in maps.items():
            r0, c0 = info["crop_origin"][side]
            rows = row[r0 : r0 + h, c0 : c0 + w].astype(np.int64)
            self.index[side] = rows * self.raw_shape[1] + col[r0 : r0 + h, c0 : c0 + w]
            self.ref[side] = ref.astype(np.float32)
        res = int(info["resolution"])
        self.wy = area_weights(h, res).astype(np.float32)
        self.wx = area_weights(w, res // 2).astype(np.float32)

    def pad(self, raw: np.ndarray, side: str) -> np.ndarray:
        flat = raw.reshape(*raw.shape[:-3], -1, 3)
        gray = bgr_to_gray(np.take(flat, self.index[side], axis=-2)).astype(np.float32)
        diff = gray - self.ref[side]
        # the representation's channels, truncated to uint8 as the dataset stores them
        bright = np.clip(self.scale * np.maximum(diff, 0.0), 0, 255).astype(np.uint8)
        dark = np.clip(self.scale * np.maximum(-diff, 0.0), 0, 255).astype(np.uint8)
        # separable area weights: rows, then columns (two small matmuls per channel)
        small = [self.wy @ c.astype(np.float32) @ self.wx.T for c in (gray, bright, dark)]
        return np.clip(np.rint(np.stack(small, axis=-1)), 0, 255).astype(np.uint8)

    def __call__(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        for name, a in zip(RAW_TACTILE, (left, right), strict=True):
            if a.shape[-3:] != (*self.raw_shape, 3):
                raise ValueError(
                    f"{name}: raw frames are {list(a.shape)}, the calibration is for "
                    f"{list(self.raw_shape)} x 3 (BGR)"
                )
        return np.concatenate([self.pad(left, "left"), self.pad(right, "right")], axis=-2)


# ------------------------------------------------------------------------ poses (UMI)
def chunk_to_actions(chunk: np.ndarray, current: np.ndarray, width: float) -> np.ndarray:
    """Un-normalized relative chunk ``(Ta, 10)``, the current pose ``(4, 4)`` and width (m) ->
    absolute actions ``(Ta, 10)`` float32: position (m), rot6d (first two rows), width (m).

    A degenerate rot6d in the chunk (both rows ~0 or parallel) keeps the current orientation:
    the robot must be commanded something every control step."""
    chunk = np.asarray(chunk, np.float64)
    rot = geometry.rot6d_to_mat(chunk[:, 3:9], degenerate="identity", eps=1e-6)
    world = np.asarray(current, np.float64) @ geometry.pos_rotmat_to_mat(chunk[:, :3], rot)
    rot6d = geometry.mat_to_rot6d(world[:, :3, :3])
    return np.concatenate([world[:, :3, 3], rot6d, width + chunk[:, 9:10]], axis=1).astype(
        np.float32
    )


# ------------------------------------------------------------------------ the artifacts
class _Artifact:
    """What a policy and an encoder share: the manifest, the program, the input spec and the
    raw-tactile processor (when the artifact reads touch)."""

    def __init__(self, root: Path, manifest: dict):
        self.root, self.manifest = Path(root), manifest
        self.program = _Program(self.root, manifest)
        self.config = json.loads((self.root / CONFIG).read_text())
        self.spec: dict[str, dict] = {
            k: {"shape": list(v["shape"]), "dtype": v["dtype"]}
            for k, v in manifest["inputs"].items()
        }
        tp = manifest.get("tactile_processing")
        self.tactile = TactileProcessor(self.root, tp) if tp else None
        self.raw_tactile_spec = (
            {
                k: {
                    "shape": self.spec["tactile_combined"]["shape"][:-3] + [*tp["raw_shape"], 3],
                    "dtype": "uint8",
                }
                for k in RAW_TACTILE
            }  # fmt: skip
            if tp
            else {}
        )

    def _inputs(self, obs: dict[str, Any], batch: int | None = None) -> dict[str, np.ndarray]:
        """Checked inputs; raw 9DTact frames (both pads) stand in for ``tactile_combined``."""
        where = f"{self.manifest['kind']} {self.root.name}"
        if self.tactile is not None and "tactile_combined" not in obs and RAW_TACTILE[0] in obs:
            raw = check_inputs(self.raw_tactile_spec, obs, where, batch)
            obs = {**obs, "tactile_combined": self.tactile(*(raw[k] for k in RAW_TACTILE))}
        out = check_inputs(self.spec, obs, where, batch)
        if self.program.batch != -1 and next(iter(out.values())).shape[0] != self.program.batch:
            raise ValueError(f"{where}: exported for batch {self.program.batch} only")
        return out

    def __repr__(self) -> str:
        src = self.manifest.get("source", {})
        return (
            f"{type(self).__name__}({self.root}, run {src.get('run_dir')}, step {src.get('step')})"
        )


class TactileEncoder(_Artifact):
    """A pretrained tactile encoder: ``{"tactile_combined": (B, K, R, R, 3) uint8}`` (the
    ``K`` most recent processed frames, last = current; or ``tactile_left_raw`` and
    ``tactile_right_raw`` ``(B, K, 480, 640, 3)`` uint8 BGR) -> ``(B, D)`` float32 features
    (``encode_tactile(history)`` of the run)."""

    def __call__(self, inputs: dict[str, Any]) -> np.ndarray:
        x = self._inputs(inputs)["tactile_combined"].astype(np.float32) / 255.0
        return np.asarray(self.program(x))


class Policy(_Artifact):
    """A trained policy with its observation history and action queue.

    ``spec``: one control step's observation, batch first (``B`` robots or episodes run in
    lock step): ``camera0_rgb`` ``(B, S, S, 3)`` uint8 RGB, ``robot0_eef_pos`` ``(B, 3)`` m,
    ``robot0_eef_rot_axis_angle`` ``(B, 3)`` rad, ``robot0_gripper_width`` ``(B, 1)`` m and,
    with touch, ``tactile_combined`` ``(B, R, R, 3)`` uint8 (or ``raw_tactile_spec``'s raw
    frames of both pads). ``policy(obs) -> (B, 10)`` float32: the absolute target of this
    control step (position m, rot6d, width m). Call :meth:`reset` at each episode's start.
    """

    def __init__(self, root: Path, manifest: dict):
        super().__init__(root, manifest)
        p = manifest["policy"]
        self.obs_horizon, self.history_frames = p["obs_horizon"], p["history_frames"]
        self.action_execute, self.control_hz = p["action_execute"], p["control_hz"]
        self.uses_touch = p["tactile"] != "none"
        stats = json.loads((self.root / STATS).read_text())
        self.stats = {k: (np.asarray(v["mean"], np.float32), np.asarray(v["std"], np.float32))
                      for k, v in stats.items()}  # fmt: skip
        self.impl = manifest["prng_impl"]
        self.base_seed = 0
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Forget the history and the queue; the sampling noise restarts from ``seed``."""
        self.history: list[dict[str, np.ndarray]] = []
        self.queue: np.ndarray | None = None  # (B, k, 10) actions still to execute
        self.last_chunk: np.ndarray | None = None  # (B, Ta, 10) the newest plan, absolute
        self.key = jax.random.fold_in(jax.random.key(self.base_seed, impl=self.impl),
                                      0 if seed is None else seed)  # fmt: skip
        self.plans = 0

    @property
    def keep(self) -> int:
        """Observations a plan needs: the observation steps and the tactile history before."""
        return self.obs_horizon + self.history_frames - 1

    def __call__(self, obs: dict[str, Any]) -> np.ndarray:
        batch = self.history[-1]["camera0_rgb"].shape[0] if self.history else None
        step = self._inputs(obs, batch)
        self.history = (self.history + [step])[-self.keep :]
        if self.queue is None or self.queue.shape[1] == 0:
            self.queue = self.plan()
        action, self.queue = self.queue[:, 0], self.queue[:, 1:]
        return action

    def model_inputs(self) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """``(normalized model inputs, current poses (B, 4, 4), current widths (B,))`` from the
        history, as ``exumi_jax.data.policy_samples.observation`` builds a training sample."""
        h = self.history
        t = len(h) - 1
        steps = np.maximum(np.arange(t - self.obs_horizon + 1, t + 1), 0)
        poses = pose_mats(np.stack([o["robot0_eef_pos"] for o in h], 1),
                          np.stack([o["robot0_eef_rot_axis_angle"] for o in h], 1))  # fmt: skip
        widths = np.stack([o["robot0_gripper_width"][:, 0] for o in h], 1).astype(np.float64)
        rel = geometry.relative_pose(poses[:, -1:], poses[:, steps])  # (B, To, 4, 4)
        b = rel.shape[0]
        prop = np.concatenate(
            [rel[..., :3, 3], geometry.mat_to_rot6d(rel[..., :3, :3]), widths[:, steps, None]],
            axis=-1,
        ).astype(np.float32)
        mean, std = self.stats["proprio"]
        inputs = {
            "obs_rgb": np.stack([h[s]["camera0_rgb"] for s in steps], 1).astype(np.float32) / 255.0,
            "obs_proprio": ((prop - mean) / std).astype(np.float32),
        }
        if self.uses_touch:
            hist = np.maximum(steps[:, None] + np.arange(-self.history_frames + 1, 1)[None], 0)
            tac = np.stack([h[i]["tactile_combined"] for i in hist.reshape(-1)], 1)
            tac = tac.reshape(b, *hist.shape, *tac.shape[2:])
            inputs["obs_tactile"] = tac.astype(np.float32) / 255.0
        return inputs, poses[:, -1], widths[:, -1]

    def plan(self) -> np.ndarray:
        """Sample a chunk from the history: ``(B, action_execute, 10)`` absolute actions."""
        inputs, current, width = self.model_inputs()
        self.key, sub = jax.random.split(self.key)
        chunk = np.asarray(self.program(inputs, jax.random.key_data(sub)))
        mean, std = self.stats["action"]
        chunk = (chunk * std + mean).astype(np.float32).astype(np.float64)
        self.last_chunk = np.stack(
            [chunk_to_actions(c, p, w) for c, p, w in zip(chunk, current, width, strict=True)]
        )
        self.plans += 1
        return self.last_chunk[:, : self.action_execute]
