import numpy as np
import pytest

from exumi_jax.hw.streams import (
    NpzChunkWriter,
    StreamCounters,
    VideoChunkWriter,
    iter_video_stream,
    list_chunks,
    read_npz_stream,
)


def test_npz_chunks_roundtrip_and_open_chunk_is_the_only_loss(tmp_path):
    w = NpzChunkWriter(tmp_path / "g", {"time": np.float64, "raw": np.uint16}, chunk_s=1.0)
    for i in range(37):
        w.append(time=0.1 * i, raw=(4090 + i) % 4096)
    # chunks close when a row is >= 1 s after the chunk's first row: 11 rows each
    assert len(list_chunks(tmp_path / "g", "npz")) == 3
    assert sorted(p.name for p in (tmp_path / "g").iterdir())[0] == "chunk_000000.npz"
    # a crash now: the 4 open rows are lost, nothing on disk is partial
    got = read_npz_stream(tmp_path / "g")
    assert len(got["time"]) == 33 and got["raw"].dtype == np.uint16
    w.close()
    got = read_npz_stream(tmp_path / "g")
    np.testing.assert_allclose(got["time"], 0.1 * np.arange(37))
    assert got["raw"][6] == 0  # the wrapped reading survives as 0
    # a second writer on the same folder appends, never overwrites
    w2 = NpzChunkWriter(tmp_path / "g", {"time": np.float64, "raw": np.uint16})
    w2.append(time=9.0, raw=1)
    w2.close()
    assert len(read_npz_stream(tmp_path / "g")["time"]) == 38
    with pytest.raises(KeyError, match="row fields"):
        w2.append(time=1.0)


def test_corrupt_chunk_is_named(tmp_path):
    w = NpzChunkWriter(tmp_path, {"time": np.float64})
    w.append(time=1.0)
    w.close()
    (tmp_path / "chunk_000001.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="chunk_000001.npz"):
        read_npz_stream(tmp_path)
    with pytest.raises(FileNotFoundError, match="no chunk"):
        read_npz_stream(tmp_path / "missing")


def test_video_chunks_roundtrip_with_times(tmp_path):
    w = VideoChunkWriter(tmp_path, fps=30, chunk_s=0.2)
    frames = [np.full((26, 34, 3), 10 * i, np.uint8) for i in range(17)]
    for i, f in enumerate(frames):
        w.append(f, 100.0 + i / 30)
    w.close()
    assert len(list_chunks(tmp_path, "mp4")) == len(list_chunks(tmp_path, "npy")) == 3
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp files left
    got = list(iter_video_stream(tmp_path))
    assert len(got) == 17
    np.testing.assert_allclose([t for t, _ in got], 100.0 + np.arange(17) / 30)
    assert got[5][1].shape == (26, 34, 3)
    assert abs(float(got[5][1].mean()) - 50) < 4  # lossy codec, right frame
    with pytest.raises(ValueError, match="frame size"):
        w.append(np.zeros((28, 34, 3), np.uint8), 200.0)


def test_odd_frame_size_is_refused(tmp_path):
    with pytest.raises(ValueError, match="must be even"):
        VideoChunkWriter(tmp_path, fps=30).append(np.zeros((23, 32, 3), np.uint8), 0.0)


def test_video_times_mismatch_is_named(tmp_path):
    w = VideoChunkWriter(tmp_path, fps=30)
    for i in range(4):
        w.append(np.zeros((16, 16, 3), np.uint8), float(i))
    w.close()
    np.save(tmp_path / "chunk_000000.npy", np.arange(6.0))
    with pytest.raises(ValueError, match="chunk_000000.mp4: 4 frames decoded, 6 times"):
        list(iter_video_stream(tmp_path))


def test_counters_record_drops_and_faults():
    c = StreamCounters("pose")
    c.count("malformed", "x")
    c.count("malformed", "y")
    c.count("before_world")
    assert c.dropped == 3 and c.malformed == 2 and c.drops["before_world"] == 1
    c.fault("socket closed")
    d = c.to_dict()
    assert d["dead"] and c.faults[0]["stream"] == "pose" and "socket" in c.faults[0]["message"]


def test_lossless_codec_option_roundtrips_exactly(tmp_path):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (24, 32, 3), dtype=np.uint8) for _ in range(5)]
    w = VideoChunkWriter(tmp_path, fps=30, fourcc="FFV1")
    for i, f in enumerate(frames):
        w.append(f, float(i))
    w.close()
    got = [f for _, f in iter_video_stream(tmp_path)]
    assert all(np.array_equal(a, b) for a, b in zip(got, frames, strict=True))
