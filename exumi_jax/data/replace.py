"""Write an output (a dataset, an artifact) without risking what is there: write into a hidden
temporary sibling, rename it into place when complete, and replace only an output this code
wrote that holds nothing of the user's. What a killed writer leaves behind is cleaned up (or,
for an old copy it had moved aside, put back) by the next writer in the same folder."""

from __future__ import annotations

import contextlib
import json
import os
import re
import secrets
import shutil
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from exumi_jax.data.zarr_backend import WRITER, StoreError

__all__ = [
    "staged_output", "is_our_dataset", "require_replaceable", "remove_dead_leftovers",
    "LEFTOVER",
]  # fmt: skip

# what a zarr v2 dataset of ours holds at its top level; anything else is the user's
DATASET_ENTRIES = frozenset({".zattrs", ".zgroup", ".zmetadata", "data", "meta"})
# the hidden siblings a writer makes beside ``<name>``: ``.<name>.partial-<pid>-<token>`` (the
# new output being written) and ``.<name>.old-<pid>-<token>`` (the old one moved aside while the
# new one is renamed in); ``replaced`` is the name earlier artifact exports used for the latter
LEFTOVER = re.compile(
    r"^\.(?P<name>.+)\.(?P<what>partial|old|replaced)-(?P<pid>\d+)(?:-[0-9a-f]+)?(?:\.zip)?$"
)


def _inside(a: Path, b: Path) -> bool:
    """``a`` is ``b`` or lies inside it (real paths)."""
    a, b = a.resolve(), b.resolve()
    return a == b or b in a.parents


@contextlib.contextmanager
def staged_output(
    out: str | os.PathLike,
    overwrite: bool = False,
    sources: Iterable[str | os.PathLike] = (),
    require_ours: Callable[[Path], None] | None = None,
) -> Iterator[Path]:
    """Write a new output (directory or ``.zip``) at ``out`` without risking what is there.

    Yields a temporary sibling path to write to (not yet created); on success it is renamed to
    ``out`` (an old output is moved aside first, and deleted only once the new one is in), on
    any failure (Ctrl-C included) it is removed and ``out`` is as it was. Refuses
    (``FileExistsError``) when ``out`` exists without ``overwrite`` or when ``require_ours(out)``
    raises (default :func:`require_replaceable`: a dataset of ours holding nothing else),
    (``PermissionError``) when its folder cannot be written, and (:class:`StoreError`) when
    ``out`` is one of ``sources``, inside one, or holds one.
    """
    out = Path(out)
    require_ours = require_ours or require_replaceable
    for src in sources:
        src = Path(src)
        if _inside(out, src) or _inside(src, out):
            raise StoreError(
                f"out={out} would overwrite the source {src}; write to another path"
                if _inside(out, src) and out.resolve() == src.resolve()
                else f"out={out} and the source {src} overlap (one is inside the other); "
                "write to another path"
            )
    parent = out.absolute().parent
    remove_dead_leftovers(parent)  # first: it may put a killed writer's old copy back at out
    _check_target(out, overwrite, require_ours)
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise PermissionError(f"out={out}: cannot create {parent} ({err.strerror})") from err
    if not os.access(parent, os.W_OK | os.X_OK):
        raise PermissionError(f"out={out}: {parent} is not writable (read-only?)")
    suffix = ".zip" if out.name.endswith(".zip") else ""
    token = f"{os.getpid()}-{secrets.token_hex(4)}"
    tmp = parent / f".{out.name}.partial-{token}{suffix}"
    try:
        yield tmp
        if out.exists() or out.is_symlink():
            _check_target(out, overwrite, require_ours)  # it may have changed meanwhile
            aside = parent / f".{out.name}.old-{token}{suffix}"
            os.rename(out, aside)
            try:
                os.rename(tmp, out)
            except BaseException:
                os.rename(aside, out)
                raise
            _remove(aside)
        else:
            os.rename(tmp, out)
    finally:
        _remove(tmp)  # gone already once renamed into place


def _check_target(out: Path, overwrite: bool, require_ours: Callable[[Path], None]) -> None:
    if out.exists() or out.is_symlink():
        if not overwrite:
            raise FileExistsError(f"{out} exists; pass overwrite=true to replace it")
        require_ours(out)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def _pid_alive(pid: int) -> bool:
    """Whether ``pid`` runs on this machine (one we may not signal runs: it is kept)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # PermissionError: another user's process
        return True
    return True


def remove_dead_leftovers(parent: str | os.PathLike) -> list[Path]:
    """Clean up what killed writers left in ``parent`` (names of :data:`LEFTOVER` whose pid no
    longer runs on this host): half-written ``partial`` copies are removed; an ``old`` copy is
    put back as ``<name>`` when ``<name>`` is missing (the writer died between its two renames,
    so it is the only copy), else removed. Returns what was removed or put back; prints a line
    for each."""
    parent, done = Path(parent), []
    try:
        entries = sorted(parent.iterdir())
    except OSError:
        return done
    for entry in entries:
        m = LEFTOVER.match(entry.name)
        if m is None or _pid_alive(int(m["pid"])):
            continue
        target = parent / m["name"]
        try:
            if m["what"] != "partial" and not (target.exists() or target.is_symlink()):
                os.rename(entry, target)
                print(
                    f"restored {target} from {entry}, left by a writer (pid {m['pid']}) that died"
                )
            else:
                _remove(entry)
                print(
                    f"removed {entry}, left by a writer (pid {m['pid']}) that is no longer running"
                )
            done.append(entry)
        except OSError:  # another writer got to it first, or no permission: leave it
            pass
    return done


def is_our_dataset(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a dataset this code wrote (``written_by`` / format-version attrs)."""
    path = Path(path)
    try:
        if path.is_dir():
            attrs_file = path / ".zattrs"
            attrs = json.loads(attrs_file.read_text()) if attrs_file.is_file() else {}
        elif path.is_file() and path.name.endswith(".zip"):
            import zipfile

            with zipfile.ZipFile(path) as zf:
                attrs = json.loads(zf.read(".zattrs")) if ".zattrs" in zf.namelist() else {}
        else:
            return False
    except (OSError, ValueError, KeyError):
        return False
    return attrs.get("written_by") == WRITER or "exumi_format_version" in attrs


def require_replaceable(out: Path) -> None:
    """``FileExistsError`` unless ``out`` is a dataset this code wrote that holds nothing else
    (a file or folder of the user's inside it would be deleted with it)."""
    if not is_our_dataset(out):
        raise FileExistsError(
            f"{out} exists and is not a dataset written by exumi_jax; overwrite=true replaces "
            "only those. Choose another out= or remove it yourself."
        )
    foreign = (
        sorted(e.name for e in os.scandir(out) if e.name not in DATASET_ENTRIES)
        if out.is_dir()
        else []
    )
    if foreign:
        raise FileExistsError(
            f"{out} holds files that are not part of the dataset ({', '.join(foreign[:5])}"
            f"{', ...' if len(foreign) > 5 else ''}); overwrite=true would delete them: move "
            "them out first, or choose another out="
        )
