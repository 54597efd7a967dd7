"""Damaged datasets are named, never read as zeros: truncated and undecodable chunks, lost
metadata, empty episodes, implausible low-dim values, and statistics that follow the chunks."""

from __future__ import annotations

import os
import subprocess
import sys
import zlib
from pathlib import Path

import numcodecs
import numpy as np
import pytest
import zarr

from exumi_jax.data.check import check_dataset
from exumi_jax.data.stats import StatsCache, frame_activity
from exumi_jax.data.store import StoreError, create_dataset, open_dataset
from exumi_jax.sim.synthetic import SyntheticConfig, generate_dataset

REPO = Path(__file__).resolve().parents[1]


def _episode(n: int, seed: int, hw: int = 8) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "camera0_rgb": rng.integers(0, 255, (n, hw, hw, 3), dtype=np.uint8),
        "tactile_combined": rng.integers(0, 255, (n, hw, hw, 3), dtype=np.uint8),
        "robot0_eef_pos": rng.uniform(-0.5, 0.5, (n, 3)).astype(np.float32),
        "robot0_eef_rot_axis_angle": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
        "robot0_gripper_width": rng.uniform(0, 0.1, (n, 1)).astype(np.float32),
        "timestamp": 10.0 + np.arange(n) / 30.0,
    }


def _write(path: Path, lengths=(6, 5, 7), compressor=None) -> Path:
    store = create_dataset(path, compressor=compressor)
    for i, n in enumerate(lengths):
        store.append_episode(_episode(n, seed=i))
    return path


@pytest.fixture()
def dataset(tmp_path) -> Path:
    """16 px synthetic play data: its image chunks are small enough that Blosc stores them as a
    plain copy (header + raw bytes)."""
    path = tmp_path / "d.zarr"
    cfg = SyntheticConfig(episodes=3, seed=1, resolution=16, episode_seconds=1.0)
    generate_dataset(path, cfg, progress=False)
    return path


def _problems(report) -> str:
    return "\n".join(report.problems)


# ---------------------------------------------------------------------- 1. truncated chunks
def test_a_truncated_blosc_image_chunk_is_an_error_not_zeros(dataset):
    """Case: a short Blosc (plain-copy) chunk decoded without error before."""
    chunk = dataset / "data" / "tactile_combined" / "4.0.0.0"
    data = chunk.read_bytes()
    chunk.write_bytes(data[:400])
    ds = open_dataset(dataset)
    with pytest.raises(
        StoreError,
        match=r"data/tactile_combined chunk '4\.0\.0\.0' \(frame 4: episode 0, frame 4\) is "
        rf"truncated or damaged: 400 bytes, expected {len(data)} \(its Blosc header\)",
    ):
        ds.take(0, [3, 4], keys=["tactile_combined"])
    ds.take(0, [3, 5], keys=["tactile_combined"])  # the others still read
    for full in (False, True):  # the structural check reads only headers; both name it
        report = check_dataset(dataset, full=full, progress=False)
        assert not report.ok
        assert "'4.0.0.0' (frame 4: episode 0, frame 4) is truncated" in _problems(report)
        assert f"400 bytes, expected {len(data)}" in _problems(report)


def test_a_truncated_uncompressed_chunk_is_an_error_with_expected_bytes(tmp_path):
    """Case: compressor None (UMI writes low-dim arrays so): the length is one raw chunk."""
    path = tmp_path / "umi.zarr"
    root = zarr.open_group(str(path), mode="w")
    data, meta = root.create_group("data"), root.create_group("meta")
    eps = [_episode(4, 0), _episode(5, 1)]
    for key in eps[0]:
        value = np.concatenate([e[key] for e in eps])
        data.array(key, value, chunks=(4,) + value.shape[1:], compressor=None)
    meta.array("episode_ends", np.array([4, 9]), compressor=None)
    chunk = path / "data" / "robot0_eef_pos" / "1.0"
    chunk.write_bytes(chunk.read_bytes()[:20])
    with pytest.raises(
        StoreError,
        match=r"data/robot0_eef_pos chunk '1\.0' \(frames 4-7, from episode 1, frame 0\) is "
        r"truncated or damaged: 20 bytes, expected 48 \(one uncompressed chunk\)",
    ):
        open_dataset(path).episode(1)
    assert "expected 48" in _problems(check_dataset(path, progress=False))


# ---------------------------------------------------------------------- 2. undecodable chunks
def test_undecodable_chunks_name_the_chunk_and_check_lists_every_one(tmp_path):
    """Cases: 'error during blosc decompression: -1' (a lz4 stream overwritten, its header
    intact) and 'cannot reshape' (a zlib chunk of the wrong size): both surfaced before as bare
    codec errors and stopped check_dataset at the first."""
    blosc = _write(tmp_path / "blosc.zarr")
    chunk = blosc / "data" / "robot0_eef_pos" / "0.0"
    data = bytearray(chunk.read_bytes())
    assert data[2] & 0x02 == 0  # compressed, not a plain copy
    data[16:] = b"\xff" * (len(data) - 16)
    chunk.write_bytes(bytes(data))
    with pytest.raises(
        StoreError,
        match=r"data/robot0_eef_pos chunk '0\.0' \(frames 0-4095, from episode 0, frame 0\) "
        r"does not decode \(RuntimeError: error during blosc decompression: -1\)",
    ):
        open_dataset(blosc).episode(1)

    path = _write(tmp_path / "zlib.zarr", compressor=numcodecs.Zlib(level=1))
    for frame in (1, 3, 8):  # two in episode 0, one in episode 1
        (path / "data" / "tactile_combined" / f"{frame}.0.0.0").write_bytes(zlib.compress(b"x" * 9))
    ds = open_dataset(path)
    with pytest.raises(
        StoreError,
        match=r"zlib\.zarr: data/tactile_combined chunk '1\.0\.0\.0' \(frame 1: episode 0, "
        r"frame 1\) does not decode \(ValueError: cannot reshape",
    ):
        ds.episode(0)
    report = check_dataset(path, full=True, progress=False)
    text = _problems(report)
    for frame, (e, f) in {1: (0, 1), 3: (0, 3), 8: (1, 2)}.items():
        assert f"chunk '{frame}.0.0.0' (frame {frame}: episode {e}, frame {f}) does not" in text
    assert len(report.problems) == 3, text
    assert all("\n" not in p for p in report.problems)


# ---------------------------------------------------------------------- 3. structure
def test_check_lists_a_lost_zarray_and_a_broken_zattrs(dataset):
    """Cases: an array whose .zarray is deleted was simply not there (check ok); a broken
    .zattrs raised a bare JSONDecodeError."""
    (dataset / "data" / "robot0_gripper_width" / ".zarray").unlink()
    (dataset / ".zattrs").write_text("{ not json")
    report = check_dataset(dataset, progress=False)
    text = _problems(report)
    assert not report.ok
    assert f"{dataset}: data/robot0_gripper_width has no .zarray" in text
    assert f"{dataset}: .zattrs is not valid JSON" in text
    assert check_dataset(dataset, full=True, progress=False).problems  # no crash either


def test_check_flags_zero_episodes_and_exits_1(tmp_path):
    """Case: a dataset without episodes was reported ok."""
    path = tmp_path / "empty.zarr"
    create_dataset(path)
    report = check_dataset(path, full=True, progress=False)
    assert "meta/episode_ends commits no episodes" in _problems(report)
    res = subprocess.run(
        [sys.executable, "-m", "experiments.check_dataset", f"path={path}", "progress=false"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 1, res.stderr
    assert "commits no episodes" in res.stdout


def test_an_empty_episode_mid_dataset_is_listed_and_the_full_check_goes_on(tmp_path):
    """Case: validate=full crashed ('cannot reshape array of size 0') on an empty episode."""
    path = _write(tmp_path / "d.zarr")
    root = zarr.open_group(str(path), mode="r+")
    root["meta/episode_ends"].resize((4,))
    root["meta/episode_ends"][:] = [6, 6, 11, 18]
    report = check_dataset(path, full=True, progress=False)
    assert report.problems == [f"{path}: meta/episode_ends: episode 1 is empty (it ends at "
                               "frame 6, where episode 0 ends)"]  # fmt: skip
    assert report.episodes == 4 and report.active_share is not None


def test_a_truncated_episode_ends_chunk_names_its_file(tmp_path):
    """Case: the error said 'cannot reshape' without the array or chunk."""
    path = _write(tmp_path / "d.zarr")
    chunk = path / "meta" / "episode_ends" / "0"
    chunk.write_bytes(chunk.read_bytes()[:100])
    with pytest.raises(
        StoreError,
        match=r"meta/episode_ends chunk '0' is truncated or damaged: 100 bytes, expected 32768",
    ):
        open_dataset(path)
    report = check_dataset(path, progress=False)
    assert "meta/episode_ends chunk '0' is truncated" in _problems(report)


# ---------------------------------------------------------------------- 4. value ranges
def _set(path: Path, key: str, frame: int, value) -> None:
    arr = zarr.open_group(str(path), mode="r+")["data"][key]
    row = arr[frame]
    row[...] = value
    arr[frame] = row


def test_implausible_low_dim_values_are_errors_naming_key_episode_and_frame(tmp_path):
    """Cases: positions of 1e30 m, widths of 1e20 m, rotation vectors of 1e6 rad and a
    timestamp going backwards all passed the check and trained."""
    path = _write(tmp_path / "d.zarr")  # episodes of 6, 5, 7 frames
    _set(path, "robot0_eef_pos", 6 + 2, [1e30, 0, 0])
    _set(path, "robot0_gripper_width", 11 + 4, 1e20)
    _set(path, "robot0_eef_rot_axis_angle", 3, [1e6, 0, 0])
    ts = zarr.open_group(str(path), mode="r+")["data"]["timestamp"]
    ts[11 + 5] = ts[11 + 3]
    ds = open_dataset(path)
    with pytest.raises(
        StoreError,
        match=r"data/robot0_eef_pos is 1e\+30 m at episode 1, frame 2, outside the plausible "
        r"\|robot0_eef_pos\| <= 10 m",
    ):
        ds.episode(1)
    with pytest.raises(StoreError, match=r"robot0_gripper_width is 1e\+20 m at episode 2, frame 4"):
        ds.lowdim(["robot0_gripper_width"])
    with pytest.raises(StoreError, match=r"robot0_eef_rot_axis_angle is 1e\+06 rad at episode 0"):
        ds.take(0, [3], keys=["robot0_eef_rot_axis_angle"])
    with pytest.raises(StoreError, match=r"data/timestamp goes backwards at episode 2, frame 5"):
        ds.frames(2, keys=["timestamp"])
    text = _problems(check_dataset(path, progress=False))
    for needle in ("robot0_eef_pos is 1e+30 m at episode 1, frame 2",
                   "robot0_gripper_width is 1e+20 m at episode 2, frame 4",
                   "robot0_eef_rot_axis_angle is 1e+06 rad at episode 0, frame 3",
                   "timestamp goes backwards at episode 2, frame 5"):  # fmt: skip
        assert needle in text, text


def test_values_at_the_edge_of_the_ranges_and_clocks_restarting_per_episode_read(tmp_path):
    path = _write(tmp_path / "d.zarr")
    _set(path, "robot0_gripper_width", 0, -0.005)  # calibration slack below zero
    _set(path, "robot0_eef_rot_axis_angle", 1, [0, 0, 2 * np.pi])
    ts = zarr.open_group(str(path), mode="r+")["data"]["timestamp"]
    ts[6:11] = np.arange(5) / 30.0  # episode 1's clock starts before episode 0's ends
    assert check_dataset(path, full=True, progress=False).ok


# ---------------------------------------------------------------------- 5. statistics cache
def test_statistics_follow_a_chunk_rewritten_in_place(tmp_path):
    """Case: a chunk file rewritten in place (same name, same size) kept stale statistics: the
    cache key only saw folder and .zarray stamps."""
    path = _write(tmp_path / "d.zarr", compressor=numcodecs.Blosc("lz4", clevel=0))
    cache_dir = tmp_path / "cache"
    ds = open_dataset(path)
    first = frame_activity(ds, 10.0, cache=StatsCache(ds, cache_dir))
    chunk = path / "data" / "tactile_combined" / "2.0.0.0"
    folder_stamp = chunk.parent.stat().st_mtime_ns
    old = chunk.read_bytes()
    frame = np.zeros((1, 8, 8, 3), np.uint8)
    frame[..., 1] = 255  # a strong bulge everywhere: frame 2 becomes fully active
    new = numcodecs.Blosc("lz4", clevel=0).encode(frame)
    assert len(new) == len(old) and new != old
    st = chunk.stat()
    with open(chunk, "r+b") as f:  # in place: same inode, same size
        f.write(new)
    os.utime(chunk, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    assert chunk.stat().st_ino == st.st_ino and chunk.parent.stat().st_mtime_ns == folder_stamp
    ds = open_dataset(path)
    second = frame_activity(ds, 10.0, cache=StatsCache(ds, cache_dir))
    assert first[2].tolist() != [1.0, 1.0]
    assert second[2].tolist() == [1.0, 1.0]
    np.testing.assert_array_equal(np.delete(second, 2, 0), np.delete(first, 2, 0))
