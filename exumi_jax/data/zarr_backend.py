"""The zarr storage under a dataset: chunk stores that refuse to invent data, the errors
the store raises, and the codecs it reads.

zarr v2 fills an absent chunk with the fill value; for a replay buffer every committed frame
has its chunk, so the stores here raise :class:`MissingChunkError` instead. JPEG-XL and the
other ``imagecodecs`` codecs that UMI datasets use are registered on import.
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import numcodecs
import zarr

__all__ = [
    "missing_chunks",
    "StoreError",
    "MissingChunkError",
    "NonFiniteValueError",
    "FORMAT_VERSION",
    "WRITER",
    "default_compressor",
    "directory_store",
    "open_zarr_store",
    "describe_error",
]

FORMAT_VERSION = 1
WRITER = "exumi_jax"  # attrs["written_by"] of every store this code writes (and may replace)

try:  # JPEG-XL and friends, as used by UMI datasets. Optional at import, required to decode.
    from imagecodecs.numcodecs import register_codecs as _register_imagecodecs

    _register_imagecodecs()
except ImportError:  # pragma: no cover - imagecodecs is a pinned dependency
    pass


class StoreError(RuntimeError):
    """The dataset store is missing, truncated or inconsistent; the message names the path."""


class MissingChunkError(StoreError):
    """A chunk file of a committed frame is missing (an incomplete copy, a deleted file)."""


class NonFiniteValueError(StoreError):
    """A float array holds NaN or inf; the message names the key, episode and frame."""


class _StrictChunks:
    """Store mixin: a chunk that zarr asks for and the store lacks is an error, not zeros.

    zarr v2 reads chunks through ``getitems`` and fills absent ones with the fill value; for a
    replay buffer every committed frame has its chunk, so an absent one means lost data.
    """

    label = ""

    def getitems(self, keys, *, contexts):
        got = super().getitems(keys, contexts=contexts)
        missing = [k for k in keys if k not in got]
        if missing:
            array, _, chunk = missing[0].rpartition("/")
            raise MissingChunkError(
                f"{self.label}: {array} chunk {chunk!r} is missing"
                + (f" (and {len(missing) - 1} more in this read)" if len(missing) > 1 else "")
                + "; the dataset is incomplete (a partial copy or a deleted file)"
            )
        return got


class _DirectoryStore(_StrictChunks, zarr.storage.DirectoryStore):
    pass


class _ZipStore(_StrictChunks, zarr.storage.ZipStore):
    pass


def default_compressor() -> numcodecs.abc.Codec:
    return numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.NOSHUFFLE)


def directory_store(path: Path) -> Any:
    """A writable directory store at ``path`` whose missing chunks are errors."""
    store = _DirectoryStore(str(path))
    store.label = str(path)
    return store


def open_zarr_store(path: Path, mode: str) -> Any:
    name = path.name
    if name.endswith(".zip"):
        if mode != "r":
            raise StoreError(f"{path}: zip datasets are read-only here; write a directory store")
        store = _ZipStore(str(path), mode="r")
    else:
        store = _DirectoryStore(str(path))
    store.label = str(path)
    return store


def describe_error(err: BaseException) -> str:
    """One line for an exception; zarr leaves some messages unformatted (``'%r'`` + args)."""
    args = getattr(err, "args", ())
    if len(args) > 1 and isinstance(args[0], str) and "%" in args[0]:
        try:
            return f"{type(err).__name__}: {args[0] % tuple(args[1:])}"
        except (TypeError, ValueError):
            pass
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}".rstrip(": ")


def missing_chunks(store: Any, arr: zarr.Array, frames: int) -> list[str]:
    """The store keys of the chunks holding frames ``[0, frames)`` of ``arr`` that the store
    lacks (zarr itself would read them as zeros), in chunk order."""
    if frames == 0:
        return []
    grid = [range(-(-frames // arr.chunks[0]))] + [
        range(-(-s // c)) for s, c in zip(arr.shape[1:], arr.chunks[1:], strict=True)
    ]
    expected = (arr._chunk_key(c) for c in itertools.product(*grid))
    if getattr(arr, "_dimension_separator", ".") == "/":  # nested keys: ask per chunk
        return [k for k in expected if k not in store]
    present = {f"{arr.path}/{name}" for name in store.listdir(arr.path)}
    return [k for k in expected if k not in present]
