import json
import subprocess
import sys
import zipfile

import imagecodecs
import numcodecs
import numcodecs.abc
import numcodecs.registry
import numpy as np
import pytest
import zarr
from imagecodecs.numcodecs import Jpegxl

from exumi_jax.data.convert import UMI_JPEGXL_KEYS, ConvertError, export_umi, import_dataset
from exumi_jax.data.store import create_dataset, open_dataset


def _episode(n, seed, tactile=True):
    rng = np.random.default_rng(seed)
    ep = {
        "camera0_rgb": rng.integers(0, 255, (n, 10, 14, 3), dtype=np.uint8),
        "robot0_eef_pos": rng.normal(size=(n, 3)).astype(np.float32),
        "robot0_eef_rot_axis_angle": rng.normal(size=(n, 3)).astype(np.float32),
        "robot0_gripper_width": rng.uniform(0, 0.1, (n, 1)).astype(np.float32),
    }
    if tactile:  # ours: [grey, brighter, darker]: grey is bright, the others mostly zero
        t = np.zeros((n, 10, 14, 3), np.uint8)
        t[..., 0] = rng.integers(90, 200, (n, 10, 14))
        t[:, 2:4, 3:6, 2] = rng.integers(0, 255, (n, 2, 3))
        ep["tactile_combined"] = t
    return ep


def _write_reference_style(path, eps):
    """As the reference exUMI pipeline writes: ZipStore, JPEG-XL, tactile [darker, brighter,
    grey], no timestamp, demo start/end poses (float64), no attrs."""
    store = zarr.storage.ZipStore(str(path), mode="w")
    root = zarr.group(store=store)
    data, meta = root.create_group("data"), root.create_group("meta")
    cat = {k: np.concatenate([e[k] for e in eps]) for k in eps[0]}
    if "tactile_combined" in cat:
        cat["tactile_combined"] = cat["tactile_combined"][..., ::-1]
    for e in eps:
        e["demo"] = np.concatenate([e["robot0_eef_pos"], e["robot0_eef_rot_axis_angle"]], 1)
    cat["robot0_demo_start_pose"] = np.concatenate(
        [np.repeat(e["demo"][:1], len(e["demo"]), 0) for e in eps]
    ).astype(np.float64)
    for k, v in cat.items():
        img = v.ndim == 4
        data.array(
            k, v, chunks=(1,) + v.shape[1:] if img else v.shape,
            compressor=Jpegxl(level=100, lossless=True) if img else None,
        )  # fmt: skip
    meta.array("episode_ends", np.cumsum([len(e["camera0_rgb"]) for e in eps]).astype(np.int64))
    store.close()


def test_import_reference_exumi_zip(tmp_path):
    eps = [_episode(n, n) for n in (5, 8)]
    _write_reference_style(tmp_path / "ref.zarr.zip", [dict(e) for e in eps])
    res = import_dataset(tmp_path / "ref.zarr.zip", tmp_path / "ours.zarr", progress=False)
    assert res["tactile_order"] == "reference" and res["frames"] == 13
    ds = open_dataset(tmp_path / "ours.zarr")
    ep = ds.episode(1)
    np.testing.assert_array_equal(ep["tactile_combined"], eps[1]["tactile_combined"])  # ours again
    np.testing.assert_array_equal(ep["camera0_rgb"], eps[1]["camera0_rgb"])  # lossless JPEG-XL
    np.testing.assert_allclose(ep["timestamp"], np.arange(8) / 59.94)
    assert ep["robot0_demo_start_pose"].shape == (8, 6)  # extra keys are kept
    a = ds.attrs
    assert a["tactile_source_channel_order"] == ["darker", "brighter", "grey"]
    assert any("reversed" in c for c in a["conversions"]) and any(
        "timestamp" in c for c in a["conversions"]
    )


def test_import_vision_only_umi_requires_only_what_it_has(tmp_path):
    _write_reference_style(tmp_path / "umi.zarr.zip", [_episode(6, 1, tactile=False)])
    res = import_dataset(tmp_path / "umi.zarr.zip", tmp_path / "o.zarr", progress=False)
    assert res["missing_keys"] == ["tactile_combined"] and res["tactile_order"] is None
    assert "tactile_combined" not in open_dataset(tmp_path / "o.zarr").keys


def test_ambiguous_channel_order_needs_to_be_told(tmp_path):
    ep = _episode(4, 0)
    ep["tactile_combined"][:] = 100  # all channels alike
    ep["timestamp"] = np.arange(4.0)
    store = create_dataset(tmp_path / "a.zarr")
    store.append_episode(ep)
    with pytest.raises(ConvertError) as err:
        import_dataset(tmp_path / "a.zarr", tmp_path / "b.zarr", progress=False)
    msg = str(err.value)  # says why, and the exact option that settles it
    assert "cannot tell the tactile channel order" in msg, msg
    assert msg.endswith("pass tactile_order=exumi|reference"), msg
    assert "[100.0, 100.0, 100.0]" in msg, msg  # the channel means it saw
    res = import_dataset(
        tmp_path / "a.zarr", tmp_path / "b.zarr", tactile_order="exumi", progress=False
    )
    assert res["conversions"] == []


def test_export_umi_round_trip(tmp_path):
    store = create_dataset(tmp_path / "ours.zarr", attrs={"fps": 30.0})
    eps = []
    for n in (4, 7):
        ep = _episode(n, n)
        ep["timestamp"] = 10.0 * n + np.arange(n) / 30.0
        store.append_episode(ep)
        eps.append(ep)
    store.close()
    out = tmp_path / "umi.zarr.zip"
    res = export_umi(tmp_path / "ours.zarr", out, lossless=True, progress=False)
    assert res["frames"] == 11 and zipfile.is_zipfile(out)
    names = zipfile.ZipFile(out).namelist()
    assert len(names) == len(set(names))  # every chunk written once (no duplicate zip entries)
    root = zarr.open_group(
        zarr.storage.ZipStore(str(out), mode="r"), mode="r"
    )  # plain zarr, as UMI
    assert isinstance(root["data/camera0_rgb"].compressor, Jpegxl)
    assert root["data/camera0_rgb"].chunks == (1, 10, 14, 3)
    tac = root["data/tactile_combined"][4:]
    np.testing.assert_array_equal(tac, eps[1]["tactile_combined"][..., ::-1])  # reference order
    start = root["data/robot0_demo_start_pose"][4:]
    np.testing.assert_allclose(start[-1, :3], eps[1]["robot0_eef_pos"][0])
    end = root["data/robot0_demo_end_pose"][:4]
    np.testing.assert_allclose(end[0, 3:], eps[0]["robot0_eef_rot_axis_angle"][-1])
    assert root["meta/episode_ends"][:].tolist() == [4, 11]
    # and back: the export's attrs say the order, the import reverses it again
    res = import_dataset(out, tmp_path / "back.zarr", progress=False)
    back = open_dataset(tmp_path / "back.zarr").episode(1)
    np.testing.assert_array_equal(back["tactile_combined"], eps[1]["tactile_combined"])
    np.testing.assert_array_equal(back["timestamp"], eps[1]["timestamp"])
    with pytest.raises(FileExistsError):
        export_umi(tmp_path / "ours.zarr", out, progress=False)


def test_cli(tmp_path):
    _write_reference_style(tmp_path / "r.zarr.zip", [_episode(5, 2)])
    cmd = [sys.executable, "-m", "experiments.import_zarr", f"src={tmp_path / 'r.zarr.zip'}"]
    r = subprocess.run(
        cmd + [f"out={tmp_path / 'o.zarr'}", "progress=false"], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    assert "channels reversed" in r.stdout
    r = subprocess.run(
        [sys.executable, "-m", "experiments.import_zarr", f"src={tmp_path / 'none.zarr'}", f"out={tmp_path / 'x.zarr'}"],
        capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode == 1 and "none.zarr" in r.stderr.strip().splitlines()[-1]


class UmiJpegXlStandIn(numcodecs.abc.Codec):
    """What a UMI / exUMI user's environment registers under imagecodecs' id: the codec class of
    ``diffusion_policy/codecs/imagecodecs_numcodecs.py`` (UMI d095ba9, exUMI main and tpp),
    with the same ``__init__`` signature; it decodes with ``imagecodecs.jpegxl_decode``."""

    codec_id = "imagecodecs_jpegxl"

    def __init__(
        self,
        level=None,
        effort=None,
        distance=None,
        lossless=None,
        decodingspeed=None,
        photometric=None,
        planar=None,
        usecontainer=None,
        index=None,
        keeporientation=None,
        numthreads=None,
    ):
        self.level, self.lossless, self.numthreads = level, bool(lossless), numthreads
        self.index, self.keeporientation = index, keeporientation

    def encode(self, buf):  # pragma: no cover - reading only
        raise NotImplementedError

    def decode(self, buf, out=None):
        return imagecodecs.jpegxl_decode(
            buf, index=self.index, keeporientation=self.keeporientation,
            numthreads=self.numthreads, out=out,
        )  # fmt: skip


@pytest.fixture
def umi_codec(monkeypatch):
    """A function that registers the stand-in under imagecodecs' id for the rest of the test,
    as UMI's import does (zarr builds every array's codec from that registry, for writing too,
    so the export is written first)."""

    def register():
        monkeypatch.setitem(
            numcodecs.registry.codec_registry, "imagecodecs_jpegxl", UmiJpegXlStandIn
        )
        return UmiJpegXlStandIn

    return register


def _ours(tmp_path, eps, name="ours.zarr", **attrs):
    store = create_dataset(tmp_path / name, attrs={"fps": 30.0, **attrs})
    for i, ep in enumerate(eps):
        ep.setdefault("timestamp", 10.0 * i + np.arange(len(next(iter(ep.values())))) / 30.0)
        store.append_episode(ep)
    store.close()
    return tmp_path / name


def test_the_stand_in_refuses_the_config_imagecodecs_writes(umi_codec):
    """The failure UMI users saw: the installed imagecodecs' own config has keys UMI's class
    does not take."""
    config = {k: v for k, v in Jpegxl(level=99).get_config().items() if k != "id"}
    with pytest.raises(TypeError, match="unexpected keyword"):
        umi_codec()(**config)


@pytest.mark.parametrize("lossless", [False, True])
@pytest.mark.parametrize("suffix", [".zarr.zip", ".zarr"])
def test_export_opens_with_umis_codec_class(tmp_path, umi_codec, lossless, suffix):
    eps = [_episode(n, n) for n in (3, 5)]
    src = _ours(tmp_path, [dict(e) for e in eps])
    out = tmp_path / f"umi{suffix}"
    export_umi(src, out, lossless=lossless, progress=False)
    umi_codec = umi_codec()
    store = (
        zarr.storage.ZipStore(str(out), mode="r")
        if suffix.endswith(".zip")
        else zarr.storage.DirectoryStore(str(out))
    )
    root = zarr.open_group(store, mode="r")
    ends = root["meta/episode_ends"][:]
    assert ends.tolist() == [3, 8]
    for key in root["data"].array_keys():  # every array reads, as UMI's ReplayBuffer needs
        arr = root["data"][key]
        assert arr.shape[0] == ends[-1], key
        got = arr[:]
        if key in ("camera0_rgb", "tactile_combined"):
            assert isinstance(arr.compressor, umi_codec)
            stored = json.loads(store[f"data/{key}/.zarray"])["compressor"]
            assert set(stored) == {"id", *UMI_JPEGXL_KEYS}
            want = np.concatenate([e[key] for e in eps])
            if key == "tactile_combined":
                want = want[..., ::-1]
            if lossless:
                np.testing.assert_array_equal(got, want)
            else:  # level 99 re-encodes: close, not equal
                assert np.abs(got.astype(int) - want).mean() < 8
    for key in ("robot0_eef_pos", "robot0_gripper_width"):  # low-dim: bit-exact
        np.testing.assert_array_equal(root["data"][key][:], np.concatenate([e[key] for e in eps]))
    store.close()


def test_demo_poses_come_from_the_source_when_it_has_them(tmp_path):
    """UMI shares one demo's start / end pose across the episodes cut from it: an export must
    not replace them with each episode's own first / last pose."""
    eps = [_episode(n, n) for n in (4, 6)]
    demo_start = np.array([0.1, 0.2, 0.3, 0.0, 0.1, 0.2])
    demo_end = np.array([0.4, 0.5, 0.6, 0.3, 0.2, 0.1])
    for ep in eps:
        n = len(ep["camera0_rgb"])
        ep["robot0_demo_start_pose"] = np.tile(demo_start, (n, 1))
        ep["robot0_demo_end_pose"] = np.tile(demo_end, (n, 1))
    src = _ours(tmp_path, [dict(e) for e in eps])
    res = export_umi(src, tmp_path / "umi.zarr.zip", lossless=True, progress=False)
    assert set(res["demo_poses"].values()) == {"source"}
    root = zarr.open_group(zarr.storage.ZipStore(str(tmp_path / "umi.zarr.zip"), mode="r"), "r")
    np.testing.assert_array_equal(
        root["data/robot0_demo_start_pose"][:], np.tile(demo_start, (10, 1))
    )
    np.testing.assert_array_equal(root["data/robot0_demo_end_pose"][:], np.tile(demo_end, (10, 1)))
    assert root.attrs["demo_poses"]["robot0_demo_end_pose"] == "source"
    # without them they are computed per episode, and the attrs say so
    plain = _ours(tmp_path, [_episode(4, 4)], name="plain.zarr")
    res = export_umi(plain, tmp_path / "plain_umi.zarr", progress=False)
    assert all(v.startswith("computed") for v in res["demo_poses"].values())


@pytest.mark.parametrize(
    "drop", [["robot0_eef_pos", "robot0_eef_rot_axis_angle", "robot0_gripper_width"],
             ["robot0_gripper_width"], ["camera0_rgb"]],
)  # fmt: skip
def test_a_store_umi_cannot_read_is_refused_and_nothing_is_left(tmp_path, drop):
    eps = [{k: v for k, v in _episode(n, n).items() if k not in drop} for n in (3, 4)]
    required = sorted({*eps[0], "timestamp"})
    src = _ours(tmp_path, eps, required_keys=required)
    out = tmp_path / "umi.zarr.zip"
    with pytest.raises(ConvertError) as err:
        export_umi(src, out, progress=False)
    msg = str(err.value)
    assert "\n" not in msg and all(k in msg.split("has no")[1] for k in drop)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ours.zarr"]  # nothing left behind
