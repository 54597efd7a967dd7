"""The zarr storage under a dataset: chunk stores that refuse to invent data, the errors
the store raises, and the codecs it reads.

zarr v2 fills an absent chunk with the fill value; for a replay buffer every committed frame
has its chunk, so the stores here raise :class:`MissingChunkError` instead. A chunk file that is
shorter or longer than its own header says (Blosc) or than one uncompressed chunk (no
compressor) is a :class:`CorruptChunkError` when it is read: Blosc stores small incompressible
chunks as a plain copy and decodes a truncated one without complaint. A chunk that fails to
decode is a :class:`CorruptChunkError` naming the array and the chunk, not the codec's bare
message (:class:`CheckedArray`). JPEG-XL and the other ``imagecodecs`` codecs that UMI datasets
use are registered on import; their chunk lengths are not checked (no length in a header).
"""

from __future__ import annotations

import itertools
import json
import os
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numcodecs
import numpy as np
import zarr

__all__ = [
    "missing_chunks",
    "StoreError",
    "MissingChunkError",
    "CorruptChunkError",
    "NonFiniteValueError",
    "ImplausibleValueError",
    "CheckedArray",
    "open_array",
    "BLOSC_HEADER_BYTES",
    "FORMAT_VERSION",
    "WRITER",
    "default_compressor",
    "directory_store",
    "open_zarr_store",
    "describe_error",
    "chunk_location",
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


class CorruptChunkError(StoreError):
    """A chunk file is truncated, overlong or does not decode; the message names the array, the
    chunk key, its first frame and episode, and (for a length) the expected and actual bytes."""


class NonFiniteValueError(StoreError):
    """A float array holds NaN or inf; the message names the key, episode and frame."""


class ImplausibleValueError(StoreError):
    """A low-dim value is outside its plausible range (``schema.VALUE_RANGES``) or timestamps go
    backwards within an episode; the message names the key, episode, frame and the limit."""


# The Blosc header: version, versionlz, flags, typesize (1 byte each), then uint32 LE nbytes
# (decoded size), blocksize and cbytes (the whole compressed chunk, header included).
BLOSC_HEADER_BYTES = 16
_BLOSC_NBYTES, _BLOSC_CBYTES = 4, 12


@dataclass(frozen=True)
class _ChunkLayout:
    """What the length of one chunk file of an array must be.

    ``codec`` is the compressor id (None: uncompressed); ``raw_nbytes`` the bytes of one decoded
    chunk (itemsize * prod(chunks)), None when filters or an object dtype make it unknown;
    ``frames`` the frames per chunk along axis 0.
    """

    codec: str | None
    raw_nbytes: int | None
    frames: int

    @classmethod
    def from_meta(cls, meta: dict) -> _ChunkLayout | None:
        """From a parsed ``.zarray``; None when its fields cannot be read."""
        try:
            chunks = [int(c) for c in meta["chunks"]]
            compressor = meta.get("compressor")
            codec = None if compressor is None else str(compressor["id"])
            dtype = np.dtype(_descr(meta["dtype"]))
        except (KeyError, TypeError, ValueError):
            return None
        plain = not meta.get("filters") and not dtype.hasobject
        raw = int(dtype.itemsize * np.prod(chunks, dtype=np.int64)) if plain else None
        return cls(codec, raw, chunks[0] if chunks else 1)

    @classmethod
    def of_array(cls, arr: zarr.Array) -> _ChunkLayout:
        plain = not arr.filters and not arr.dtype.hasobject
        raw = int(arr.dtype.itemsize * np.prod(arr.chunks, dtype=np.int64)) if plain else None
        codec = None if arr.compressor is None else str(arr.compressor.codec_id)
        return cls(codec, raw, arr.chunks[0] if arr.chunks else 1)

    def problem(self, size: int, head: bytes) -> str | None:
        """Why a chunk file of ``size`` bytes starting with ``head`` (at least the first
        :data:`BLOSC_HEADER_BYTES`) cannot be a whole chunk, or None when it can (or when the
        codec records no length)."""
        if self.codec is None:
            if self.raw_nbytes is not None and size != self.raw_nbytes:
                return f"{size} bytes, expected {self.raw_nbytes} (one uncompressed chunk)"
            return None
        if self.codec != "blosc":
            return None  # JPEG-XL, zstd, ...: no length to compare with
        if size < BLOSC_HEADER_BYTES:
            return f"{size} bytes, shorter than the {BLOSC_HEADER_BYTES}-byte Blosc header"
        if len(head) < BLOSC_HEADER_BYTES:
            return None
        (nbytes,) = struct.unpack_from("<I", head, _BLOSC_NBYTES)
        (cbytes,) = struct.unpack_from("<I", head, _BLOSC_CBYTES)
        if size != cbytes:
            return f"{size} bytes, expected {cbytes} (its Blosc header)"
        if self.raw_nbytes is not None and nbytes != self.raw_nbytes:
            return (
                f"its Blosc header decodes to {nbytes} bytes, expected {self.raw_nbytes} "
                "(one chunk of this array)"
            )
        return None


def _descr(dtype: Any) -> Any:
    """A ``.zarray`` dtype (a string or a structured list of lists) as numpy takes it."""
    if isinstance(dtype, list):
        return [tuple(_descr(f) if isinstance(f, list) else f for f in field) for field in dtype]
    return dtype


def chunk_location(
    array: str, chunk: str, frames_per_chunk: int, locate: Callable[[int], tuple[int, int]] | None
) -> str:
    """``"frame 7: episode 0, frame 7"`` (or ``"frames 0-4095, from episode 0, frame 0"``) for
    chunk ``chunk`` (its name, e.g. ``"7.0.0.0"``) of a
    ``data/`` array whose chunks hold ``frames_per_chunk`` frames; ``""`` where frames do not
    apply (``meta/`` arrays) or the chunk name is not a grid index."""
    if locate is None or not array.startswith("data/"):
        return ""
    first = chunk.replace("/", ".").split(".")[0]
    if not first.isdigit():
        return ""
    frame = int(first) * frames_per_chunk
    try:
        episode, rel = locate(frame)
    except Exception:  # noqa: BLE001 - a location is a courtesy; the error itself must surface
        return ""
    if frames_per_chunk == 1:
        return f"frame {frame}: episode {episode}, frame {rel}"
    return f"frames {frame}-{frame + frames_per_chunk - 1}, from episode {episode}, frame {rel}"


class _StrictChunks:
    """Store mixin: a chunk that zarr asks for and the store lacks is an error, not zeros, and
    a chunk whose length does not fit its header is an error, not a short decode.

    zarr v2 reads chunks through ``getitems`` and fills absent ones with the fill value; for a
    replay buffer every committed frame has its chunk, so an absent one means lost data.
    Every chunk read (``__getitem__``, which ``getitems`` and zarr's partial writes use) checks
    the file's length against the array's ``.zarray`` (see :class:`_ChunkLayout`).

    ``label`` names the dataset in errors; ``locate`` (global frame -> ``(episode, frame)``, set
    by the :class:`~exumi_jax.data.store.DatasetStore`) lets errors name the episode.
    """

    label = ""
    locate: Callable[[int], tuple[int, int]] | None = None

    def _layouts(self) -> dict[str, _ChunkLayout | None]:
        # per array path; a store object is created per open, so the dict lives on the instance
        cache = self.__dict__.get("_layout_cache")
        if cache is None:
            cache = self.__dict__["_layout_cache"] = {}
        return cache

    def _layout_of_key(self, key: str) -> tuple[str, str, _ChunkLayout | None]:
        """``(array path, chunk name, layout)`` of a chunk key; the array is the nearest
        ancestor with a ``.zarray`` (nested chunk keys hold several ``/``)."""
        cache = self._layouts()
        parts = key.split("/")
        for cut in range(len(parts) - 1, 0, -1):
            array = "/".join(parts[:cut])
            if array not in cache:
                try:
                    raw = super().__getitem__(f"{array}/.zarray")
                except KeyError:
                    cache[array] = None
                    continue
                try:
                    cache[array] = _ChunkLayout.from_meta(json.loads(raw))
                except ValueError:
                    cache[array] = None  # a broken .zarray: reading the array reports it
                    return array, "/".join(parts[cut:]), None
            if cache[array] is not None:
                return array, "/".join(parts[cut:]), cache[array]
        array, _, chunk = key.rpartition("/")
        return array, chunk, None

    def chunk_error(self, key: str, what: str) -> CorruptChunkError:
        """A :class:`CorruptChunkError` for chunk ``key`` (``what`` says what is wrong)."""
        array, chunk, layout = self._layout_of_key(key)
        where = chunk_location(array, chunk, layout.frames if layout else 1, self.locate)
        return CorruptChunkError(
            f"{self.label}: {array} chunk {chunk!r}" + (f" ({where})" if where else "") + f" {what}"
        )

    def _check_length(self, key: str, data: Any) -> None:
        name = key.rpartition("/")[2]
        if not name or name.startswith("."):  # .zarray, .zattrs, .zgroup
            return
        _, _, layout = self._layout_of_key(key)
        if layout is None:
            return
        view = memoryview(data).cast("B")
        why = layout.problem(len(view), bytes(view[:BLOSC_HEADER_BYTES]))
        if why is not None:
            raise self.chunk_error(key, f"is truncated or damaged: {why}")

    def __getitem__(self, key):
        data = super().__getitem__(key)
        self._check_length(key, data)
        return data

    def __setitem__(self, key, value):
        if key.endswith(".zarray"):  # an array (re)created: its layout may differ
            self._layouts().clear()
        super().__setitem__(key, value)

    def __delitem__(self, key):
        self._layouts().clear()
        super().__delitem__(key)

    def rmdir(self, path=None):
        self._layouts().clear()
        return super().rmdir(path)

    def getitems(self, keys, *, contexts):
        got = super().getitems(keys, contexts=contexts)
        missing = [k for k in keys if k not in got]
        if missing:
            array, chunk, layout = self._layout_of_key(missing[0])
            where = chunk_location(array, chunk, layout.frames if layout else 1, self.locate)
            raise MissingChunkError(
                f"{self.label}: {array} chunk {chunk!r} is missing"
                + (f" ({where})" if where else "")
                + (f" (and {len(missing) - 1} more in this read)" if len(missing) > 1 else "")
                + "; the dataset is incomplete (a partial copy or a deleted file)"
            )
        return got

    def _size_and_head(self, key: str) -> tuple[int, bytes]:
        """A chunk file's length and its first :data:`BLOSC_HEADER_BYTES` (without reading it
        all)."""
        raise NotImplementedError

    def chunk_problems(self, arr: zarr.Array, frames: int) -> list[str]:
        """One line per chunk file holding frames ``[0, frames)`` of ``arr`` whose length does
        not fit its header (Blosc) or one uncompressed chunk; absent chunks are
        :func:`missing_chunks`'s. Reads only the headers."""
        layout = _ChunkLayout.of_array(arr)
        if frames == 0 or layout.codec not in (None, "blosc") or layout.raw_nbytes is None:
            return []
        out = []
        for key in _chunk_keys(arr, frames):
            try:
                size, head = self._size_and_head(key)
            except (KeyError, FileNotFoundError):
                continue  # missing: listed by missing_chunks
            why = layout.problem(size, head)
            if why is not None:
                out.append(str(self.chunk_error(key, f"is truncated or damaged: {why}")))
        return out


class _DirectoryStore(_StrictChunks, zarr.storage.DirectoryStore):
    def __getstate__(self) -> dict:
        # the locator is the DatasetStore's method and the layouts a cache: neither travels
        state = dict(self.__dict__)
        state.pop("locate", None)
        state.pop("_layout_cache", None)
        return state

    def _size_and_head(self, key: str) -> tuple[int, bytes]:
        with open(os.path.join(self.path, self._normalize_key(key)), "rb") as f:
            return os.fstat(f.fileno()).st_size, f.read(BLOSC_HEADER_BYTES)


class _ZipStore(_StrictChunks, zarr.storage.ZipStore):
    def _size_and_head(self, key: str) -> tuple[int, bytes]:
        with self.mutex:
            size = self.zf.getinfo(key).file_size
            with self.zf.open(key) as f:
                return size, f.read(BLOSC_HEADER_BYTES)


class CheckedArray(zarr.Array):
    """A zarr array whose chunk decode errors (``error during blosc decompression: -1``,
    ``cannot reshape array``) are :class:`CorruptChunkError` naming the dataset, the array,
    the chunk and its episode and frame.

    A read that fails is diagnosed afterwards, chunk by chunk: reads that succeed cost nothing
    extra.
    """

    def _diagnose(self, keys: list[str]) -> CorruptChunkError | None:
        store = self.chunk_store
        for key in keys:
            try:
                cdata = store[key]
            except KeyError:
                continue
            except StoreError as found:  # a length check fired for this chunk
                return found if isinstance(found, CorruptChunkError) else None
            try:
                self._decode_chunk(cdata)
            except Exception as bad:  # noqa: BLE001 - any codec error means this chunk is bad
                what = f"does not decode ({describe_error(bad)})"
                if hasattr(store, "chunk_error"):
                    return store.chunk_error(key, what)
                return CorruptChunkError(f"{self.path} chunk {key.rpartition('/')[2]!r} {what}")
        return None

    def _chunk_getitems(self, lchunk_coords, *args, **kwargs):
        try:
            return super()._chunk_getitems(lchunk_coords, *args, **kwargs)
        except StoreError:
            raise
        except Exception as err:
            found = self._diagnose([self._chunk_key(c) for c in lchunk_coords])
            if found is None:
                raise
            raise found from err

    def _process_for_setitem(self, ckey, *args, **kwargs):
        # a partial write decodes the chunk it extends
        try:
            return super()._process_for_setitem(ckey, *args, **kwargs)
        except StoreError:
            raise
        except Exception as err:
            found = self._diagnose([ckey])
            if found is None:
                raise
            raise found from err


def open_array(group: zarr.Group, key: str) -> CheckedArray:
    """``group[key]`` as a :class:`CheckedArray` (the same store, path and settings)."""
    path = f"{group.path}/{key}" if group.path else key
    return CheckedArray(
        group.store,
        path=path,
        read_only=group.read_only,
        chunk_store=group.chunk_store,
        synchronizer=group.synchronizer,
    )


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


def _chunk_keys(arr: zarr.Array, frames: int):
    """The store keys of the chunks holding frames ``[0, frames)`` of ``arr``, in chunk order."""
    grid = [range(-(-frames // arr.chunks[0]))] + [
        range(-(-s // c)) for s, c in zip(arr.shape[1:], arr.chunks[1:], strict=True)
    ]
    return (arr._chunk_key(c) for c in itertools.product(*grid))


def missing_chunks(store: Any, arr: zarr.Array, frames: int) -> list[str]:
    """The store keys of the chunks holding frames ``[0, frames)`` of ``arr`` that the store
    lacks (zarr itself would read them as zeros), in chunk order."""
    if frames == 0:
        return []
    expected = _chunk_keys(arr, frames)
    if getattr(arr, "_dimension_separator", ".") == "/":  # nested keys: ask per chunk
        return [k for k in expected if k not in store]
    present = {f"{arr.path}/{name}" for name in store.listdir(arr.path)}
    return [k for k in expected if k not in present]
