"""The artifact on disk: its file names, format version and manifest, read and checked (every
file the runtime reads listed with its SHA-256), and the errors of the runtime."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "exumi-deploy"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
FUNCTION = "function.jaxexport"
PARAMS = "params.npz"
STATS = "stats.json"
CALIBRATION = "tactile_calibration.npz"
CONFIG = "config.json"
RAW_TACTILE = ("tactile_left_raw", "tactile_right_raw")
KINDS = ("policy", "tactile_encoder")
POLICY_INPUTS = (
    "camera0_rgb",
    "robot0_eef_pos",
    "robot0_eef_rot_axis_angle",
    "robot0_gripper_width",
)


class ArtifactError(ValueError):
    """An artifact that cannot be used: corrupted, incomplete, or of another format version."""


class ObservationError(ValueError):
    """An observation that must not be acted on: a non-finite or implausible float value (see
    :data:`POSITION_LIMIT_M` and the other limits). Nothing of it is remembered or queued."""


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def required_files(manifest: dict[str, Any]) -> list[str]:
    """The files the runtime reads for this manifest's artifact: each must be listed in
    ``manifest["files"]`` with its checksum."""
    names = [FUNCTION, PARAMS, CONFIG]
    if manifest.get("kind") == "policy":
        names.append(STATS)
    if manifest.get("tactile_processing"):
        names.append(CALIBRATION)
    return names


def _section(manifest: dict, key: str, path: Path, kind: type = dict) -> Any:
    if key not in manifest:
        raise ArtifactError(f"{path}: no {key!r}; not a complete artifact manifest (re-export)")
    if not isinstance(manifest[key], kind):
        raise ArtifactError(f"{path}: {key!r} is {manifest[key]!r}, expected a {kind.__name__}")
    return manifest[key]


def _check_size(size: Any) -> bool:
    """A spec size: ``-1`` (any) or positive (a bool is no size)."""
    return isinstance(size, int) and not isinstance(size, bool) and (size == -1 or size > 0)


def _check_structure(manifest: dict, path: Path) -> None:
    """The sections the runtime reads, each of the type it reads it as; input shapes whose
    sizes are ``-1`` or positive and dtypes numpy knows."""
    kind = _section(manifest, "kind", path, str)
    if kind not in KINDS:
        raise ArtifactError(f"{path}: unknown artifact kind {kind!r} (expected one of {KINDS})")
    batch = _section(manifest, "batch", path, int)
    if not _check_size(batch):
        raise ArtifactError(f"{path}: batch {batch!r}; -1 (symbolic) or a positive size")
    inputs = _section(manifest, "inputs", path)
    if not inputs:
        raise ArtifactError(f"{path}: 'inputs' is empty; the program takes no observation")
    for name, spec in inputs.items():
        where = f"{path}: inputs[{name!r}]"
        shape = spec.get("shape") if isinstance(spec, dict) else None
        if not isinstance(shape, list) or not shape or not all(map(_check_size, shape)):
            raise ArtifactError(
                f"{where} shape {shape}: a list of sizes, batch first, each -1 (any) or positive"
            )
        try:
            if not isinstance(spec.get("dtype"), str):
                raise TypeError
            np.dtype(spec["dtype"])
        except TypeError as err:
            raise ArtifactError(f"{where} dtype {spec.get('dtype')!r} is no numpy dtype") from err
    needs = ["tactile_combined"] if kind == "tactile_encoder" else list(POLICY_INPUTS)
    if kind == "policy":
        policy = _section(manifest, "policy", path)
        for key in ("obs_horizon", "history_frames", "action_execute", "control_hz", "tactile"):
            if key not in policy:
                raise ArtifactError(f"{path}: no {key!r} in 'policy'")
        _section(manifest, "prng_impl", path, str)
        needs += ["tactile_combined"] if policy["tactile"] != "none" else []
    if manifest.get("tactile_processing"):
        needs.append("tactile_combined")  # the raw frames' spec is derived from its shape
    missing = sorted(set(needs) - set(inputs))
    if missing:
        raise ArtifactError(f"{path}: 'inputs' lacks {missing} (a {kind} reads them)")


def read_manifest(root: str | Path) -> dict[str, Any]:
    """The validated manifest of the artifact ``root``: its format and version are this
    module's, it has every section the runtime reads, every file it lists is present with its
    recorded checksum, and every file the runtime reads (:func:`required_files`) is listed."""
    root = Path(root)
    path = root / MANIFEST
    if not path.is_file():
        raise ArtifactError(f"{root}: no {MANIFEST}; not an exported artifact")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ArtifactError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(manifest, dict):
        raise ArtifactError(f"{path}: a JSON {type(manifest).__name__}, not an object")
    if manifest.get("format") != FORMAT:
        raise ArtifactError(f"{path}: format {manifest.get('format')!r}, expected {FORMAT!r}")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise ArtifactError(
            f"{path}: format version {version}, this exumi_jax.deploy reads version "
            f"{FORMAT_VERSION}; re-export the run with this version (python -m experiments.export)"
        )
    files = _section(manifest, "files", path)
    for name, entry in files.items():
        f = root / name
        if not f.is_file():
            raise ArtifactError(f"{root}: {name} is listed in the manifest but missing")
        if not isinstance(entry, dict) or "sha256" not in entry:
            raise ArtifactError(f"{path}: files[{name!r}] has no sha256")
        if sha256_file(f) != entry["sha256"]:
            raise ArtifactError(
                f"{f}: checksum mismatch (the file was changed or corrupted after export)"
            )
    _check_structure(manifest, path)
    # a file read without a checksum could be anything: the manifest must vouch for each
    for name in required_files(manifest):
        if name not in files:
            raise ArtifactError(
                f"{root / name}: {name} is not listed in the manifest's files (no checksum "
                "to verify it by); the artifact is incomplete or was edited, re-export it"
            )
    return manifest
