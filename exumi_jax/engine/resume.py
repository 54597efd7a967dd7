"""Does a new config fit the run being resumed? :func:`check_resume` compares the saved config
(checkpoint meta, or ``config.json``) with the new one, key by key.

What a change means depends on the job, so each trainer passes its :class:`ResumeKeys`:
``structural`` keys never fit the saved state (parameter shapes, optimizer tree, inputs) and
are always refused, but for ``structural_except`` (memory/compute choices, the
initialisation); ``data`` keys fit the state but make the run another experiment and need
``resume=force``. The engine adds its own: where the run lives and how it reports is never
compared (:data:`IGNORED`), and the resolved dataset, ``trainer.seed`` and
``trainer.batch_size`` are data keys of every job (:data:`ENGINE_DATA`). Other changes are
allowed and returned as a note. :class:`~exumi_jax.engine.errors.ResumeMismatch` lists the keys.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from exumi_jax.engine.errors import ResumeMismatch

__all__ = ["ResumeKeys", "Change", "config_changes", "check_resume", "IGNORED", "ENGINE_DATA"]

# keys no resume check looks at: where the run lives and how it reports
IGNORED = ("run_dir", "wandb", "distributed", "resume")
# changes that make every job another experiment
ENGINE_DATA = ("data_path", "trainer.seed", "trainer.batch_size")


@dataclass(frozen=True)
class ResumeKeys:
    """A job's config keys (dotted prefixes) by what a change of them means on resume."""

    structural: tuple[str, ...] = ()
    structural_except: tuple[str, ...] = ()
    data: tuple[str, ...] = ()


def _under(key: str, prefixes: Iterable[str]) -> bool:
    return any(key == p or key.startswith(p + ".") for p in prefixes)


def _flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in tree.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _fmt(v: Any) -> str:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return str(v)
    return json.dumps(v)


@dataclass(frozen=True)
class Change:
    """One differing config key: ``kind`` is ``structural``, ``data`` or ``other``."""

    key: str
    old: Any
    new: Any
    kind: str

    def __str__(self) -> str:
        return f"{self.key}: {_fmt(self.old)} -> {_fmt(self.new)}"


def _kind(key: str, keys: ResumeKeys) -> str:
    if _under(key, keys.structural) and not _under(key, keys.structural_except):
        return "structural"
    if _under(key, (*ENGINE_DATA, *keys.data)):
        return "data"
    return "other"


def _resolved(path: str) -> str:
    return str(Path(path).expanduser().resolve()) if path else ""


def config_changes(
    old: Mapping[str, Any],
    new: Mapping[str, Any],
    keys: ResumeKeys,
    old_data_path: str | None = None,
    new_data_path: str | None = None,
) -> list[Change]:
    """The differing leaves of two config trees (``asdict`` of a job's config, JSON form), as
    dotted keys, classified by ``keys``. ``data.path`` counts as changed only when it names another
    directory; the resolved dataset paths (``*_data_path``, when both are given) are compared
    too, as ``data_path``. Keys present on one side only are ignored (another code version)."""
    a, b = _flatten(old), _flatten(new)
    changes = []
    for key in sorted(a.keys() & b.keys()):
        if _under(key, IGNORED) or a[key] == b[key]:
            continue
        if key == "data.path" and a[key] and b[key] and _resolved(a[key]) == _resolved(b[key]):
            continue
        changes.append(Change(key, a[key], b[key], _kind(key, keys)))
    if old_data_path and new_data_path:
        o, n = _resolved(old_data_path), _resolved(new_data_path)
        if o != n and not any(c.key == "data.path" for c in changes):
            changes.append(Change("data_path", o, n, "data"))
    return changes


def check_resume(
    run_dir: str | Path,
    step: int | None,
    old: Mapping[str, Any],
    new: Mapping[str, Any],
    keys: ResumeKeys,
    force: bool = False,
    old_data_path: str | None = None,
    new_data_path: str | None = None,
) -> str | None:
    """Refuse a resume whose config does not fit (``ResumeMismatch``); otherwise the one-line
    note on what changed (None when nothing did)."""
    changes = config_changes(old, new, keys, old_data_path, new_data_path)
    where = f"run_dir {run_dir}" + (f" (checkpoint {step})" if step is not None else "")
    structural = [c for c in changes if c.kind == "structural"]
    data = [c for c in changes if c.kind == "data"]
    other = [c for c in changes if c.kind == "other"]
    if structural:
        more = f"; also {', '.join(map(str, data))}" if data else ""
        raise ResumeMismatch(
            f"{where} was trained with another model: {', '.join(map(str, structural))}{more}; "
            f"a resume cannot change the model or ablation: use a new run_dir"
        )
    if data and not force:
        raise ResumeMismatch(
            f"{where} was trained on other data or settings: {', '.join(map(str, data))}; "
            f"use a new run_dir, or resume=force to continue this run on them"
        )
    notes = []
    if data:
        notes.append(f"resume=force: continuing with {', '.join(map(str, data))}")
    if other:
        notes.append(f"changed on resume: {', '.join(map(str, other))}")
    return "; ".join(notes) or None
