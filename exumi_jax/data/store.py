"""The on-disk dataset: a UMI-style replay buffer in zarr (v2 layout).

Layout (the one UMI and the official exUMI pipeline read and write)::

    <root>/
      data/<key>            arrays concatenated over episodes along axis 0
      meta/episode_ends     int64 (E,), exclusive cumulative ends
      .zattrs               calibration, frame rate, provenance, format version

Writes are append-only and crash-safe: an episode's frames are written first and
``meta/episode_ends`` is extended last, so it is the commit point. zarr's directory store
writes every chunk through a temporary file and an atomic rename, so a crash leaves committed
frames intact; frames past the last committed end are ignored when reading and truncated
before the next append. Image arrays are chunked one frame per chunk (random access to any
frame costs one chunk decode); they are compressed with Blosc-LZ4, which decodes at memory
speed (see ``benchmarks/store_read.py``).

Reading also accepts ``.zarr.zip`` files (``zarr.ZipStore``) and stores written by other
tools, including JPEG-XL-compressed images (the ``imagecodecs`` codecs are registered here).

Opening checks what is cheap to check (every chunk file of every committed frame present,
``episode_ends`` consistent, per-frame shapes and dtypes of the schema keys); reading checks
chunks and values: a chunk that goes missing after the open, is shorter or longer than its
header says, or does not decode is an error naming the array, the chunk, its episode and frame
(zarr itself would return zeros or a bare codec message); a NaN or inf in a float array, a
low-dim value outside its plausible range (``schema.VALUE_RANGES``) or a timestamp that goes
backwards within an episode is an error naming the key, episode and frame.
``experiments.check_dataset`` lists every such problem.

Replacing a dataset (``overwrite=true`` of the CLIs) goes through
:func:`exumi_jax.data.replace.staged_output`.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numcodecs
import numpy as np
import zarr

from exumi_jax.data.layout import open_layout
from exumi_jax.data.replace import is_our_dataset, require_replaceable
from exumi_jax.data.schema import (
    IMAGE_KEYS,
    validate_episode,
)
from exumi_jax.data.values import check_order, check_values
from exumi_jax.data.zarr_backend import (
    FORMAT_VERSION,
    WRITER,
    CorruptChunkError,
    ImplausibleValueError,
    MissingChunkError,
    NonFiniteValueError,
    StoreError,
    default_compressor,
    describe_error,
    directory_store,
    missing_chunks,
    open_array,
    open_zarr_store,
)

__all__ = [
    "DatasetStore",
    "StoreError",
    "MissingChunkError",
    "CorruptChunkError",
    "NonFiniteValueError",
    "ImplausibleValueError",
    "open_dataset",
    "create_dataset",
    "is_our_dataset",
    "FORMAT_VERSION",
    "WRITER",
]

log = logging.getLogger(__name__)

LOWDIM_CHUNK = 4096


def _jsonable(value: Any) -> Any:
    """Make attrs JSON-safe (numpy scalars/arrays -> python), so zarr can store them."""
    return json.loads(json.dumps(value, default=lambda o: np.asarray(o).tolist()))


class DatasetStore:
    """A replay-buffer dataset. Use :func:`open_dataset` / :func:`create_dataset`.

    Attributes:
      path: where it lives.
      num_episodes: committed episodes.
      num_frames: committed frames (all episodes).
    """

    def __init__(
        self,
        root: zarr.Group,
        path: Path,
        store: Any,
        writable: bool,
        compressor: Any = None,
        check_chunks: bool = True,
    ):
        self._compressor = compressor or default_compressor()
        self._root = root
        self.path = path
        self._store = store
        self.writable = writable
        self._ends_arr, self._ends, self._arrays = open_layout(root, path)
        self._data = root["data"]
        if hasattr(store, "locate"):  # chunk errors name the episode and frame
            store.locate = self.episode_of
        committed = int(self._ends[-1]) if len(self._ends) else 0
        if check_chunks:
            for key, arr in self._arrays.items():
                self._check_chunks(key, arr, committed)

    def _check_chunks(self, key: str, arr: zarr.Array, committed: int) -> None:
        """Every chunk holding a committed frame of ``arr`` exists in the store."""
        missing = missing_chunks(self._store, arr, committed)
        if missing:
            first = missing[0].rpartition("/")[2]
            frame = int(first.split(".")[0]) * arr.chunks[0]
            raise MissingChunkError(
                f"{self.path}: data/{key} lacks {len(missing)} chunk file(s), first {first!r} "
                f"(frame {frame}, episode {self.episode_of(frame)[0]}); the dataset is "
                "incomplete (a partial copy or a deleted file)"
            )

    def episode_of(self, frame: int) -> tuple[int, int]:
        """``(episode, episode-relative frame)`` of a global frame index."""
        e = int(np.searchsorted(self._ends, frame, side="right"))
        start = int(self._ends[e - 1]) if e > 0 else 0
        return e, int(frame) - start

    def _check_finite(self, key: str, values: np.ndarray, global_frames: np.ndarray) -> None:
        """See :func:`exumi_jax.data.values.check_values`."""
        check_values(self.path, key, values, global_frames, self.episode_of)

    def _check_order(self, key: str, values: np.ndarray, start: int) -> None:
        """See :func:`exumi_jax.data.values.check_order`."""
        check_order(self.path, key, values, start, self._ends, self.episode_of)

    def lowdim(self, keys: Iterable[str]) -> dict[str, np.ndarray]:
        """Every committed frame of each (low-dimensional) key, values checked to be finite,
        within ``schema.VALUE_RANGES`` and (timestamps) non-decreasing within each episode."""
        n = self.num_frames
        out = {}
        for key in keys:
            self._check_key(key)
            out[key] = self._arrays[key][:n]
            self._check_finite(key, out[key], np.arange(n))
            self._check_order(key, out[key], 0)
        return out

    # ------------------------------------------------------------------ properties
    @property
    def num_episodes(self) -> int:
        return len(self._ends)

    @property
    def num_frames(self) -> int:
        return int(self._ends[-1]) if len(self._ends) else 0

    @property
    def episode_ends(self) -> np.ndarray:
        return self._ends.copy()

    @property
    def episode_lengths(self) -> np.ndarray:
        return np.diff(np.concatenate([[0], self._ends]))

    @property
    def keys(self) -> list[str]:
        return sorted(self._arrays)

    @property
    def attrs(self) -> dict[str, Any]:
        """The dataset attributes (``.zattrs``); a broken file is a StoreError naming it."""
        try:
            value = self._root.attrs.asdict()
        except ValueError as err:  # json.JSONDecodeError
            raise StoreError(
                f"{self.path}: .zattrs is not valid JSON ({describe_error(err)})"
            ) from err
        if not isinstance(value, dict):
            raise StoreError(f"{self.path}: .zattrs is not a JSON object")
        return dict(value)

    def chunk_file_problems(self) -> list[str]:
        """One line per chunk file of a committed frame (``data/`` arrays, ``meta/episode_ends``)
        whose length does not fit its Blosc header or one uncompressed chunk. Reads only the
        first bytes of each file; what a read would raise as :class:`CorruptChunkError`."""
        check = getattr(self._store, "chunk_problems", None)
        if check is None:
            return []
        out = check(self._ends_arr, len(self._ends))
        for arr in self._arrays.values():
            out += check(arr, self.num_frames)
        return out

    def frame_spec(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """key -> (per-frame shape, dtype) of what the store holds."""
        return {k: (tuple(a.shape[1:]), a.dtype) for k, a in self._arrays.items()}

    def array(self, key: str) -> zarr.Array:
        """The raw zarr array for ``key`` (all episodes; only ``[:num_frames]`` is committed)."""
        self._check_key(key)
        return self._arrays[key]

    def __len__(self) -> int:
        return self.num_episodes

    def __repr__(self) -> str:
        return f"DatasetStore({str(self.path)!r}, episodes={self.num_episodes}, frames={self.num_frames})"

    # ------------------------------------------------------------------ reading
    def _check_key(self, key: str) -> None:
        if key not in self._arrays:
            raise KeyError(f"{self.path}: unknown key {key!r}; the store holds {self.keys}")

    def _check_episode(self, i: int) -> int:
        if not isinstance(i, int | np.integer):
            raise TypeError(f"episode index must be an int, got {type(i).__name__}")
        n = self.num_episodes
        if not -n <= i < n:
            raise IndexError(f"{self.path}: episode {i} out of range ({n} episodes)")
        return int(i) % n

    def episode_bounds(self, i: int) -> tuple[int, int]:
        """Global ``[start, stop)`` frame range of episode ``i``."""
        i = self._check_episode(i)
        start = int(self._ends[i - 1]) if i > 0 else 0
        return start, int(self._ends[i])

    def episode_length(self, i: int) -> int:
        start, stop = self.episode_bounds(i)
        return stop - start

    def frames(
        self, i: int, start: int = 0, stop: int | None = None, keys: Iterable[str] | None = None
    ) -> dict[str, np.ndarray]:
        """Frames ``[start, stop)`` (episode-relative) of episode ``i`` for ``keys`` (default all)."""
        e0, e1 = self.episode_bounds(i)
        n = e1 - e0
        stop = n if stop is None else stop
        if not 0 <= start <= stop <= n:
            raise IndexError(
                f"{self.path}: frames [{start}, {stop}) outside episode {i} of length {n}"
            )
        keys = self.keys if keys is None else list(keys)
        out = {}
        for key in keys:
            self._check_key(key)
            out[key] = self._arrays[key][e0 + start : e0 + stop]
            self._check_finite(key, out[key], np.arange(e0 + start, e0 + stop))
            self._check_order(key, out[key], e0 + start)
        return out

    def take(
        self, i: int, indices: Sequence[int], keys: Iterable[str] | None = None
    ) -> dict[str, np.ndarray]:
        """Arbitrary (episode-relative) frame ``indices`` of episode ``i``, in the given order."""
        e0, e1 = self.episode_bounds(i)
        idx = np.asarray(indices, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= e1 - e0):
            raise IndexError(
                f"{self.path}: frame indices {idx.tolist()} outside episode {i} of length {e1 - e0}"
            )
        keys = self.keys if keys is None else list(keys)
        out = {}
        lo, hi = (int(idx.min()), int(idx.max()) + 1) if idx.size else (0, 0)
        for key in keys:
            self._check_key(key)
            arr = self._arrays[key]
            if key in IMAGE_KEYS or arr.ndim >= 3:
                # one chunk per frame: read only the frames asked for
                out[key] = np.stack([arr[e0 + int(j)] for j in idx]) if idx.size else arr[e0:e0]
            else:
                out[key] = arr[e0 + lo : e0 + hi][idx - lo]
            self._check_finite(key, out[key], e0 + idx)
        return out

    def episode(self, i: int, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """The whole episode ``i`` as ``dict[str, np.ndarray]``."""
        return self.frames(i, 0, None, keys)

    # ------------------------------------------------------------------ writing
    def set_attrs(self, **attrs: Any) -> None:
        """Merge dataset attributes (calibration, provenance, frame rate...)."""
        self._require_writable()
        self._root.attrs.update(_jsonable(attrs))

    def _require_writable(self) -> None:
        if not self.writable:
            raise StoreError(f"{self.path}: opened read-only")

    def append_episode(self, episode: dict[str, np.ndarray]) -> int:
        """Validate and append one episode; returns its index.

        The episode is checked completely before anything is written; then the frames are
        written and finally ``meta/episode_ends`` is extended (the commit point).
        """
        self._require_writable()
        where = f"episode {self.num_episodes} of {self.path}"
        expected = self.frame_spec() if self._arrays else None
        req = self.attrs.get("required_keys")
        n = validate_episode(
            episode, where=where, expected=expected, required=None if req is None else tuple(req)
        )
        committed = self.num_frames
        if not self._arrays:
            for key, value in episode.items():
                self._create_array(key, value)
        for key, value in episode.items():
            arr = self._arrays[key]
            if arr.shape[0] != committed:
                # leftovers of an interrupted append: they were never committed
                log.warning(
                    "%s: dropping %d uncommitted frames of data/%s",
                    self.path,
                    arr.shape[0] - committed,
                    key,
                )
            arr.resize((committed + n,) + arr.shape[1:])
            arr[committed:] = value
        self._ends = np.append(self._ends, committed + n)
        self._ends_arr.resize((len(self._ends),))
        self._ends_arr[-1] = committed + n
        return self.num_episodes - 1

    def _create_array(self, key: str, value: np.ndarray) -> None:
        frame_shape = value.shape[1:]
        per_frame = key in IMAGE_KEYS or value.ndim >= 4
        chunks = (1,) + frame_shape if per_frame else (LOWDIM_CHUNK,) + frame_shape
        self._data.create_dataset(
            key,
            shape=(0,) + frame_shape,
            chunks=chunks,
            dtype=value.dtype,
            compressor=self._compressor,
            write_empty_chunks=True,  # an absent chunk always means lost data (see _StrictChunks)
        )
        self._arrays[key] = open_array(self._data, key)

    # ------------------------------------------------------------------ derived metadata
    def read_meta(self, name: str) -> tuple[np.ndarray, dict[str, Any]] | None:
        """A cached per-frame array under ``meta/<name>`` and its attrs, or None if absent."""
        meta = self._root["meta"]
        if name not in meta:
            return None
        arr = meta[name]
        return np.asarray(arr[:]), dict(arr.attrs.asdict())

    def write_meta(self, name: str, value: np.ndarray, attrs: dict[str, Any] | None = None) -> None:
        """Cache a derived per-frame array (e.g. tactile activity) under ``meta/<name>``.

        Derived data only: the episode arrays under ``data/`` are never touched.
        """
        self._require_writable()
        if name == "episode_ends":
            raise ValueError("meta/episode_ends is the commit record and cannot be overwritten")
        meta = self._root["meta"]
        arr = meta.create_dataset(
            name, data=np.asarray(value), overwrite=True, compressor=default_compressor()
        )
        arr.attrs.update(_jsonable(attrs or {}))

    def close(self) -> None:
        if hasattr(self._store, "close"):
            self._store.close()

    def __enter__(self) -> DatasetStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_dataset(
    path: str | os.PathLike, mode: str = "r", check_chunks: bool = True
) -> DatasetStore:
    """Open an existing dataset (directory ``.zarr`` or ``.zarr.zip``).

    ``mode="r"`` reads; ``mode="a"`` appends episodes. Raises ``FileNotFoundError`` when
    nothing is at ``path`` and :class:`StoreError` when it is not a valid replay buffer or a
    chunk file of a committed frame is missing (``check_chunks=False`` skips that listing).
    """
    path = Path(path)
    if mode not in ("r", "a"):
        raise ValueError(f"mode must be 'r' or 'a', got {mode!r}")
    if not path.exists():
        raise FileNotFoundError(f"no dataset at {path}")
    try:
        store = open_zarr_store(path, mode)
        root = zarr.open_group(store=store, mode="r" if mode == "r" else "r+")
    except StoreError:
        raise
    except Exception as err:  # zarr / zipfile raise several types for a broken group
        raise StoreError(f"{path}: cannot open as a zarr group ({describe_error(err)})") from err
    try:
        return DatasetStore(root, path, store, writable=mode == "a", check_chunks=check_chunks)
    except StoreError:
        raise
    except Exception as err:  # a broken .zarray, an unknown codec, ...
        raise StoreError(f"{path}: cannot read the dataset ({describe_error(err)})") from err


def create_dataset(
    path: str | os.PathLike,
    attrs: dict[str, Any] | None = None,
    overwrite: bool = False,
    compressor: numcodecs.abc.Codec | None = None,
) -> DatasetStore:
    """Create an empty dataset directory store at ``path`` and open it for appending.

    ``compressor`` (a numcodecs codec) applies to every data array; the default, Blosc-LZ4,
    decodes faster than the loader can use frames (``benchmarks/store_read.py``).
    ``overwrite=True`` replaces only a dataset this code wrote (see :func:`is_our_dataset`);
    to replace one safely, write through :func:`exumi_jax.data.replace.staged_output`.
    """
    path = Path(path)
    if path.exists():
        if not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=true to replace it")
        require_replaceable(path)
    parent = path.absolute().parent
    if not os.access(parent, os.W_OK | os.X_OK):
        raise PermissionError(f"{path}: cannot create a dataset in {parent} (not writable)")
    store = directory_store(path)
    root = zarr.group(store=store, overwrite=True)
    root.require_group("data")
    meta = root.require_group("meta")
    meta.create_dataset(
        "episode_ends", shape=(0,), chunks=(LOWDIM_CHUNK,), dtype=np.int64, compressor=None
    )
    root.attrs.update(
        _jsonable({"exumi_format_version": FORMAT_VERSION, "written_by": WRITER, **(attrs or {})})
    )
    return DatasetStore(root, path, store, writable=True, compressor=compressor)
