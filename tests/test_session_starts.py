"""Session processing takes each video's start from its timecode (GoPro), else its creation
time, unless video_starts= gives it, and records which in the report and the dataset."""

import json
import shutil

import numpy as np
import pytest

from exumi_jax.data.raw.session import ProcessConfig, format_report, process_session
from exumi_jax.data.raw.video_meta import mp4_creation_time, set_mp4_creation_time
from exumi_jax.data.store import open_dataset
from exumi_jax.sim.synthetic_session import SessionConfig, SessionTruth, make_session

av = pytest.importorskip("av", reason="PyAV (dev extra) writes the timecode tracks")

CFG = ProcessConfig(resolution=32, rgb_resolution=32, progress=False)
FPS = 30
AHEAD = 0.2  # the camera clock's constant offset, as its timecodes show it (6 frames)


def add_timecode(path, start: float) -> None:
    """Remux ``path`` with a ``tmcd`` track saying ``start`` (UTC time of day, to the frame);
    the MP4 creation time (1 s) is kept."""
    n = round(start % 86400 * FPS)
    label = f"{n // (FPS * 3600):02d}:{n // (FPS * 60) % 60:02d}:{n // FPS % 60:02d}:{n % FPS:02d}"
    created = int(mp4_creation_time(path))
    tmp = path.with_name(path.stem + ".tc.mp4")
    with av.open(str(path)) as src, av.open(str(tmp), "w") as dst:
        out = dst.add_stream_from_template(src.streams.video[0])
        out.metadata["timecode"] = label
        for pkt in src.demux(video=0):
            if pkt.dts is not None:
                pkt.stream = out
                dst.mux(pkt)
    tmp.replace(path)
    set_mp4_creation_time(path, created)


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    root = tmp_path_factory.mktemp("raw") / "session"
    truth = make_session(root, SessionConfig(demos=3, tactile_fps=20))
    return root, truth


def _copy(raw, dest):
    shutil.copytree(raw[0], dest)
    shutil.rmtree(dest / "processed", ignore_errors=True)
    return dest


def test_start_sources_are_recorded_and_the_timecode_offset_is_absorbed(raw, tmp_path):
    _, truth = raw
    s = _copy(raw, tmp_path / "s")
    sweep_start = truth.demo_starts[0] - 2 - 8  # the fixture's sweep: 8 s, then a 2 s pause
    add_timecode(s / "latency_calibration" / "sweep.mp4", sweep_start + AHEAD)
    add_timecode(s / "videos" / "demo_000.mp4", truth.demo_starts[0] + AHEAD)
    # demo_001 keeps only its creation time; demo_002's timecode loses to video_starts
    add_timecode(s / "videos" / "demo_002.mp4", truth.demo_starts[2] + 0.5)
    (tmp_path / "starts.json").write_text(
        json.dumps({"demo_002.mp4": truth.demo_starts[2] + AHEAD})
    )
    cfg = ProcessConfig(**{**CFG.__dict__, "video_starts": str(tmp_path / "starts.json")})
    rep = process_session(s, tmp_path / "ds.zarr", cfg)

    expected = {
        "sweep.mp4": "timecode",
        "demo_000.mp4": "timecode",
        "demo_001.mp4": "creation_time",
        "demo_002.mp4": "video_starts",
    }
    assert rep["video_start_sources"] == expected
    on_disk = json.loads((s / "processed" / "report.json").read_text())
    assert on_disk["video_start_sources"] == expected
    lat = json.loads((s / "processed" / "latency.json").read_text())
    assert lat["video_start_source"] == "timecode"
    assert lat["video_start"] == pytest.approx(sweep_start + AHEAD, abs=1e-6)
    # the camera clock's constant offset goes into the latency ...
    assert abs(rep["latency_s"] - (truth.latency - AHEAD)) < 1e-3
    by = {d["video"]: d for d in rep["demos"]}
    assert {k: d["start_source"] for k, d in by.items()} == {
        k: v for k, v in expected.items() if k != "sweep.mp4"
    }
    assert by["demo_000.mp4"]["start"] == pytest.approx(truth.demo_starts[0] + AHEAD, abs=1e-6)
    assert by["demo_001.mp4"]["start"] == truth.demo_starts[1]
    assert by["demo_002.mp4"]["start"] == pytest.approx(truth.demo_starts[2] + AHEAD, abs=1e-6)
    assert all(d["kept"] for d in by.values())
    # ... so the demos with sub-second starts get the true poses at their true times
    ds = open_dataset(tmp_path / "ds.zarr")
    for i in (0, 2):
        ep = ds.episode(i)
        pos, _ = SessionTruth.tcp(ep["timestamp"] - AHEAD)
        assert np.abs(ep["robot0_eef_pos"] - pos).max() < 3e-3
    # the 1 s creation-time start cannot be absorbed: it is reported
    assert any("mixed sources: demo_001.mp4" in n for n in rep["notes"])
    assert ds.attrs["video_start_sources"] == {str(s): expected}
    assert "video starts: 1 creation_time, 2 timecode, 1 video_starts" in format_report(rep)


def test_rerun_after_timecodes_appear_adds_no_duplicates_and_flags_the_cached_latency(
    raw, tmp_path
):
    _, truth = raw
    s = _copy(raw, tmp_path / "s")
    out = tmp_path / "ds.zarr"
    first = process_session(s, out, CFG)  # no timecodes yet: creation-time starts
    assert set(first["video_start_sources"].values()) == {"creation_time"}
    n_before = open_dataset(out).num_episodes
    assert n_before == 3
    sweep_start = truth.demo_starts[0] - 2 - 8
    add_timecode(s / "latency_calibration" / "sweep.mp4", sweep_start + AHEAD)
    for k in range(3):
        add_timecode(s / "videos" / f"demo_{k:03d}.mp4", truth.demo_starts[k] + AHEAD)
    again = process_session(s, out, CFG)  # the same dataset, the cached latency.json
    assert open_dataset(out).num_episodes == n_before  # each demo is recognised, not re-added
    for d in again["demos"]:
        assert d["kept"] and d["start_source"] == "creation_time"
        assert d["reason"] == "already in the dataset (stored with its creation-time start)"
    # the cached latency was fitted on the sweep's creation-time start: said, with the fix
    note = [n for n in again["notes"] if "latency.json was fitted with sweep.mp4" in n]
    assert len(note) == 1 and "(creation_time)" in note[0] and "(timecode)" in note[0]
    assert "+200 ms" in note[0] and "to refit" in note[0]
