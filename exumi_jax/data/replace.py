"""Replace a dataset without risking what is there: write to a temporary sibling, rename it
into place on success, and never touch a source or a folder that is not one of our datasets."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path

from exumi_jax.data.zarr_backend import WRITER, StoreError

__all__ = ["staged_output", "is_our_dataset", "require_replaceable"]


def _inside(a: Path, b: Path) -> bool:
    """``a`` is ``b`` or lies inside it (real paths)."""
    a, b = a.resolve(), b.resolve()
    return a == b or b in a.parents


@contextlib.contextmanager
def staged_output(
    out: str | os.PathLike, overwrite: bool = False, sources: Iterable[str | os.PathLike] = ()
) -> Iterator[Path]:
    """Write a new dataset (directory or ``.zip``) at ``out`` without risking what is there.

    Yields a temporary sibling path to write to; on success it is renamed to ``out`` (the old
    dataset, if any, is removed only then), on failure it is removed and ``out`` is untouched.
    Refuses (``FileExistsError``) when ``out`` exists without ``overwrite`` or is not a dataset
    of ours, and (:class:`StoreError`) when ``out`` is one of ``sources``, inside one, or holds
    one.
    """
    out = Path(out)
    for src in sources:
        src = Path(src)
        if _inside(out, src) or _inside(src, out):
            raise StoreError(
                f"out={out} would overwrite the source {src}; write to another path"
                if _inside(out, src) and out.resolve() == src.resolve()
                else f"out={out} and the source {src} overlap (one is inside the other); "
                "write to another path"
            )
    if out.exists():
        if not overwrite:
            raise FileExistsError(f"{out} exists; pass overwrite=true to replace it")
        require_replaceable(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    suffix = ".zip" if out.name.endswith(".zip") else ""
    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}{suffix}")
    old = out.with_name(f".{out.name}.old-{os.getpid()}{suffix}")
    _remove(tmp)
    try:
        yield tmp
    except BaseException:
        _remove(tmp)
        raise
    if out.exists():
        os.replace(out, old)
    os.replace(tmp, out)
    _remove(old)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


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
    """``FileExistsError`` unless ``out`` is a dataset this code wrote."""
    if not is_our_dataset(out):
        raise FileExistsError(
            f"{out} exists and is not a dataset written by exumi_jax; overwrite=true replaces "
            "only those. Choose another out= or remove it yourself."
        )
