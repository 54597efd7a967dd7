"""Video starts: the GoPro timecode track (to the frame) on the MP4 creation date (1 s)."""

import os
import time
from fractions import Fraction

import cv2
import numpy as np
import pytest

from exumi_jax.data.raw.video_meta import (
    NoStartTime,
    Timecode,
    VideoError,
    mp4_creation_time,
    mp4_timecode,
    set_mp4_creation_time,
    timecode_on_day,
    video_start,
)

av = pytest.importorskip("av", reason="PyAV (dev extra) writes the timecode fixtures")

DAY = 86400
MIDNIGHT = 1_764_979_200  # 2025-12-06 00:00:00 UTC
HMS = 12 * 3600 + 34 * 60 + 56  # 12:34:56


def write_mp4(path, rate=30, timecode=None, created=None, frames=3):
    """A few 32x32 frames through PyAV; a ``tmcd`` track when ``timecode`` is given."""
    with av.open(str(path), "w") as c:
        s = c.add_stream("mpeg4", rate=Fraction(rate))
        s.width = s.height = 32
        s.pix_fmt = "yuv420p"
        if timecode is not None:
            s.metadata["timecode"] = timecode
        for i in range(frames):
            img = np.full((32, 32, 3), 8 * i % 256, np.uint8)
            for pkt in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    if created is not None:
        set_mp4_creation_time(path, created)
    return path


def test_timecode_gives_the_start_to_the_frame(tmp_path):
    # the header says 12:34:57 (1 s resolution); the timecode says frame 15 of 12:34:56
    p = write_mp4(tmp_path / "tc.mp4", 30, "12:34:56:15", created=MIDNIGHT + HMS + 1)
    tc = mp4_timecode(p)
    assert tc.label == "12:34:56:15" and tc.rate == 30 and not tc.drop_frame
    start, source = video_start(p)
    assert source == "timecode"
    assert start == pytest.approx(MIDNIGHT + HMS + 15 / 30, abs=1e-6)
    assert mp4_creation_time(p) == MIDNIGHT + HMS + 1  # unchanged: the header's own value
    # the first frame is presentation time 0 of that start
    with av.open(str(p)) as c:
        assert c.streams.video[0].metadata["timecode"] == "12:34:56:15"
        assert next(c.decode(video=0)).time == 0


@pytest.mark.parametrize(
    "rate, label",
    [
        (25, "07:00:00:24"),
        (60, "12:34:56:45"),
        ("30000/1001", "12:34:56;15"),  # drop-frame (HERO12)
        ("30000/1001", "12:34:56:15"),  # non-drop (HERO10)
        ("60000/1001", "10:01:00;04"),  # a minute whose labels ;00 ;01 ;02 ;03 are skipped
        ("60000/1001", "23:59:59;59"),
        (120, "01:02:03:100"),
    ],
)
def test_timecode_reader_agrees_with_ffmpeg(tmp_path, rate, label):
    p = write_mp4(tmp_path / "v.mp4", rate, label)
    with av.open(str(p)) as c:
        assert c.streams.video[0].metadata["timecode"] == label  # ffmpeg's own reading
    tc = mp4_timecode(p)
    assert tc.label == label and tc.rate == Fraction(rate)
    hh, mm, ss, ff = (int(x) for x in label.replace(";", ":").split(":"))
    if ";" not in label:  # a non-drop label counts whole seconds of frames
        n = round(tc.rate)
        assert tc.frame == ((hh * 60 + mm) * 60 + ss) * n + ff
    # time of day = frame number / rate; drop-frame labels keep within a frame of it
    assert tc.seconds == pytest.approx(tc.frame / float(tc.rate))
    if ";" in label or tc.rate.denominator == 1:
        assert abs(tc.seconds - ((hh * 60 + mm) * 60 + ss + ff / float(tc.rate))) < 0.1


def test_ntsc_non_drop_timecode_counts_frames_not_label_seconds():
    # HERO10-style 29.97 non-drop: the label falls behind the clock by 0.1 %; the frame
    # number / rate is the time of day (as UMI reads it)
    tc = Timecode(frame=1_358_895, rate=Fraction(30000, 1001))
    assert tc.label == "12:34:56:15"
    assert tc.seconds == pytest.approx(1_358_895 * 1001 / 30000)


def test_without_timecode_the_creation_time_is_the_start(tmp_path):
    p = tmp_path / "cv.mp4"
    w = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"mp4v"), 30, (32, 32))
    for i in range(3):
        w.write(np.full((32, 32, 3), 40 * i, np.uint8))
    w.release()
    set_mp4_creation_time(p, MIDNIGHT + HMS)
    assert mp4_timecode(p) is None
    assert (
        video_start(p)
        == (mp4_creation_time(p), "creation_time")
        == (MIDNIGHT + HMS, "creation_time")
    )
    p2 = write_mp4(tmp_path / "av.mp4", 30, None, created=MIDNIGHT + 7)  # PyAV, no timecode
    assert video_start(p2) == (MIDNIGHT + 7.0, "creation_time")


def test_a_take_started_before_midnight_is_on_the_day_before(tmp_path):
    tod = 86399 + 20 / 30  # 23:59:59:20
    # the header (written a moment later) is already on the next day
    assert timecode_on_day(tod, MIDNIGHT + 1) == pytest.approx(MIDNIGHT - 1 / 3)
    # the other way round: a header truncated to 23:59:59, the first frame after midnight
    assert timecode_on_day(0.2, MIDNIGHT - 1) == pytest.approx(MIDNIGHT + 0.2)
    # and the common case: the creation time's own day
    assert timecode_on_day(HMS + 0.5, MIDNIGHT + HMS + 1) == pytest.approx(MIDNIGHT + HMS + 0.5)
    assert timecode_on_day(HMS + 0.5, MIDNIGHT + HMS - 600) == pytest.approx(MIDNIGHT + HMS + 0.5)
    # the same through a file
    p = write_mp4(tmp_path / "late.mp4", 30, "23:59:59:20", created=MIDNIGHT + 1)
    start, source = video_start(p)
    assert source == "timecode" and start == pytest.approx(MIDNIGHT - 1 / 3, abs=1e-6)


def test_start_does_not_depend_on_the_time_zone(tmp_path):
    p = write_mp4(tmp_path / "tc.mp4", 30, "12:34:56:15", created=MIDNIGHT + HMS + 1)
    got, old = [], os.environ.get("TZ")
    try:
        for tz in ("UTC", "Asia/Shanghai", "America/Los_Angeles"):
            os.environ["TZ"] = tz
            time.tzset()
            got.append(video_start(p))
    finally:
        os.environ.pop("TZ") if old is None else os.environ.__setitem__("TZ", old)
        time.tzset()
    assert len(set(got)) == 1


def test_unreadable_files_and_missing_starts_name_the_file(tmp_path):
    missing = tmp_path / "missing.mp4"
    with pytest.raises(VideoError, match="missing.mp4: cannot read"):
        video_start(missing)
    corrupt = tmp_path / "corrupt.mp4"
    corrupt.write_bytes(b"\x00\x00\x00\x03moov" + bytes(32))  # a box shorter than its header
    with pytest.raises(VideoError, match="corrupt.mp4: cannot read the MP4 header"):
        video_start(corrupt)
    text = tmp_path / "notes.mp4"
    text.write_text("not a video at all, just some text that is long enough")
    with pytest.raises(NoStartTime, match="notes.mp4: no start time: no MP4 header"):
        video_start(text)
    # a timecode without a creation date is no start either (NoStartTime is a VideoError)
    undated = write_mp4(tmp_path / "undated.mp4", 30, "12:34:56:15")
    with pytest.raises(VideoError, match=r"undated.mp4: .*no creation time .*12:34:56:15"):
        video_start(undated)
    # a copy cut inside its frames (the header is written last) has no header at all
    whole = write_mp4(tmp_path / "whole.mp4", 30, "12:34:56:15", created=MIDNIGHT, frames=30)
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(whole.read_bytes()[:200])
    assert mp4_timecode(cut) is None
    with pytest.raises(NoStartTime, match="cut.mp4: no start time"):
        video_start(cut)
