import json
import zipfile

import numcodecs
import numpy as np
import pytest
import zarr

from exumi_jax.data.schema import EpisodeValidationError, validate_episode
from exumi_jax.data.store import StoreError, create_dataset, open_dataset


def make_episode(n=7, h=5, w=11, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "camera0_rgb": rng.integers(0, 255, (n, h, w, 3), dtype=np.uint8),
        "tactile_combined": rng.integers(0, 255, (n, h, w, 3), dtype=np.uint8),
        "robot0_eef_pos": rng.normal(size=(n, 3)).astype(np.float32),
        "robot0_eef_rot_axis_angle": rng.normal(size=(n, 3)).astype(np.float32),
        "robot0_gripper_width": rng.uniform(0, 0.1, (n, 1)).astype(np.float32),
        "timestamp": 100.0 + np.arange(n) / 30.0,
    }


def test_append_read_round_trip_and_random_access(tmp_path):
    store = create_dataset(
        tmp_path / "d.zarr", attrs={"fps": 30.0, "calibration": {"mm": np.float64(0.05)}}
    )
    eps = [make_episode(n, seed=n) for n in (7, 3, 13)]
    for ep in eps:
        store.append_episode(ep)
    ds = open_dataset(tmp_path / "d.zarr")
    assert ds.num_episodes == 3 and ds.num_frames == 23
    assert ds.episode_ends.tolist() == [7, 10, 23]
    assert ds.attrs["fps"] == 30.0 and ds.attrs["calibration"]["mm"] == 0.05
    for i, ep in enumerate(eps):
        got = ds.episode(i)
        assert set(got) == set(ep)
        for k in ep:
            np.testing.assert_array_equal(got[k], ep[k])
            assert got[k].dtype == ep[k].dtype
    part = ds.frames(2, 4, 9, keys=["tactile_combined", "timestamp"])
    np.testing.assert_array_equal(part["tactile_combined"], eps[2]["tactile_combined"][4:9])
    taken = ds.take(2, [12, 0, 5], keys=["camera0_rgb", "robot0_eef_pos"])
    np.testing.assert_array_equal(taken["camera0_rgb"], eps[2]["camera0_rgb"][[12, 0, 5]])
    np.testing.assert_array_equal(taken["robot0_eef_pos"], eps[2]["robot0_eef_pos"][[12, 0, 5]])
    # image arrays are chunked per frame (fast random access), UMI key names under data/
    assert ds.array("camera0_rgb").chunks == (1, 5, 11, 3)
    root = zarr.open_group(str(tmp_path / "d.zarr"), mode="r")
    assert root["meta/episode_ends"].dtype == np.int64


def test_bad_reads_name_the_problem(tmp_path):
    store = create_dataset(tmp_path / "d.zarr")
    store.append_episode(make_episode())
    with pytest.raises(KeyError, match="unknown key 'nope'"):
        store.episode(0, keys=["nope"])
    with pytest.raises(IndexError, match="episode 3 out of range"):
        store.episode(3)
    with pytest.raises(IndexError, match="outside episode 0"):
        store.frames(0, 2, 99)
    with pytest.raises(FileNotFoundError, match="no dataset"):
        open_dataset(tmp_path / "missing.zarr")
    with pytest.raises(FileExistsError):
        create_dataset(tmp_path / "d.zarr")
    with pytest.raises(StoreError, match="read-only"):
        open_dataset(tmp_path / "d.zarr").append_episode(make_episode())


@pytest.mark.parametrize(
    "mutate, match",
    [
        (
            lambda e: e["robot0_eef_pos"].__setitem__((4, 1), np.nan),
            "'robot0_eef_pos' has NaN or inf at frame 4",
        ),
        (
            lambda e: e["timestamp"].__setitem__(3, e["timestamp"][2]),
            "'timestamp' is not strictly increasing: frame 2",
        ),
        (lambda e: e.pop("robot0_gripper_width"), "missing required key"),
        (
            lambda e: e.__setitem__("robot0_eef_pos", e["robot0_eef_pos"].astype(np.float64)),
            "must be float32",
        ),
        (
            lambda e: e.__setitem__("robot0_gripper_width", np.zeros((7,), np.float32)),
            r"must have shape \(N, 1\)",
        ),
        (lambda e: e.__setitem__("timestamp", e["timestamp"][:5]), "has 5 frames"),
    ],
)
def test_invalid_episodes_rejected_and_nothing_lost(tmp_path, mutate, match):
    store = create_dataset(tmp_path / "d.zarr")
    good = make_episode(seed=1)
    store.append_episode(good)
    bad = make_episode(seed=2)
    mutate(bad)
    with pytest.raises(EpisodeValidationError, match=match) as info:
        store.append_episode(bad)
    assert "episode 1 of" in str(info.value)
    ds = open_dataset(tmp_path / "d.zarr")
    assert ds.num_episodes == 1
    np.testing.assert_array_equal(ds.episode(0)["camera0_rgb"], good["camera0_rgb"])


def test_store_rejects_episode_that_does_not_match_it(tmp_path):
    store = create_dataset(tmp_path / "d.zarr")
    store.append_episode(make_episode(h=5, w=11))
    with pytest.raises(EpisodeValidationError, match="the store holds"):
        store.append_episode(make_episode(h=6, w=11))
    extra = make_episode()
    extra["sim_slip"] = np.zeros(7, bool)
    with pytest.raises(EpisodeValidationError, match="unknown"):
        store.append_episode(extra)


def test_crash_mid_append_keeps_committed_episodes(tmp_path):
    """Frames written without the episode_ends commit are ignored, then overwritten."""
    path = tmp_path / "d.zarr"
    store = create_dataset(path)
    first = make_episode(5, seed=1)
    store.append_episode(first)
    # simulate a crash: data arrays extended, episode_ends not
    root = zarr.open_group(str(path), mode="r+")
    for _key, arr in root["data"].arrays():
        arr.resize((9,) + arr.shape[1:])
        arr[5:] = np.zeros((4,) + arr.shape[1:], arr.dtype) + (1 if arr.dtype != bool else 0)
    ds = open_dataset(path, mode="a")
    assert ds.num_episodes == 1 and ds.num_frames == 5
    second = make_episode(4, seed=2)
    second["timestamp"] = second["timestamp"] + 10
    ds.append_episode(second)
    again = open_dataset(path)
    assert again.episode_ends.tolist() == [5, 9]
    np.testing.assert_array_equal(again.episode(0)["tactile_combined"], first["tactile_combined"])
    np.testing.assert_array_equal(again.episode(1)["tactile_combined"], second["tactile_combined"])


def test_truncated_store_is_an_error(tmp_path):
    path = tmp_path / "d.zarr"
    store = create_dataset(path)
    store.append_episode(make_episode(6))
    root = zarr.open_group(str(path), mode="r+")
    root["data/robot0_eef_pos"].resize((3, 3))
    with pytest.raises(StoreError, match="robot0_eef_pos has 3 frames .* truncated"):
        open_dataset(path)
    (path / "meta" / "episode_ends" / ".zarray").unlink()
    with pytest.raises(StoreError):
        open_dataset(path)


def _write_umi_style(path, eps, compressor):
    """A replay buffer written the way UMI's ReplayBuffer does (zarr v2, plain zarr API)."""
    store = (
        zarr.storage.ZipStore(str(path), mode="w")
        if str(path).endswith(".zip")
        else zarr.storage.DirectoryStore(str(path))
    )
    root = zarr.group(store=store, overwrite=True)
    data, meta = root.create_group("data"), root.create_group("meta")
    for key in eps[0]:
        value = np.concatenate([e[key] for e in eps])
        img = key in ("camera0_rgb", "tactile_combined")
        chunks = (1,) + value.shape[1:] if img else value.shape
        data.array(key, value, chunks=chunks, compressor=compressor if img else None)
    meta.array("episode_ends", np.cumsum([len(e["timestamp"]) for e in eps]).astype(np.int64))
    if hasattr(store, "close"):
        store.close()


@pytest.mark.parametrize("suffix", [".zarr", ".zarr.zip"])
@pytest.mark.parametrize("codec", ["jpegxl", "blosc"])
def test_reads_umi_style_zarr_and_zipstore(tmp_path, suffix, codec):
    from imagecodecs.numcodecs import Jpegxl

    eps = [make_episode(4, h=16, w=16, seed=s) for s in (1, 2)]
    compressor = (
        Jpegxl(level=100, lossless=True) if codec == "jpegxl" else numcodecs.Blosc("zstd", 3)
    )
    path = tmp_path / f"umi{suffix}"
    _write_umi_style(path, eps, compressor)
    if suffix.endswith("zip"):
        assert zipfile.is_zipfile(path)
    ds = open_dataset(path)
    assert ds.num_episodes == 2
    np.testing.assert_array_equal(ds.episode(1)["camera0_rgb"], eps[1]["camera0_rgb"])
    np.testing.assert_array_equal(ds.episode(0)["robot0_eef_pos"], eps[0]["robot0_eef_pos"])


def test_validate_episode_returns_length_and_allows_extra_keys():
    ep = make_episode(9)
    ep["sim_normal_force"] = np.zeros((9, 2), np.float32)
    assert validate_episode(ep) == 9
    ep["sim_normal_force"][2, 1] = np.inf
    with pytest.raises(EpisodeValidationError, match="sim_normal_force"):
        validate_episode(ep)


def test_attrs_are_json(tmp_path):
    store = create_dataset(tmp_path / "d.zarr", attrs={"arr": np.arange(3)})
    store.set_attrs(source="unit-test")
    text = (tmp_path / "d.zarr" / ".zattrs").read_text()
    attrs = json.loads(text)
    assert (
        attrs["arr"] == [0, 1, 2]
        and attrs["source"] == "unit-test"
        and attrs["exumi_format_version"] == 1
    )
