"""Camera sources, timestamp pairing, stale cameras, recording and playback."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest

from perception.cameras import (
    CameraError,
    Frame,
    FrameSource,
    ImageFolderSource,
    PlaybackClock,
    StaleCamera,
    StereoPair,
    StereoRecorder,
    StereoStream,
    VideoFileSource,
    open_recording,
    open_source,
)
from perception.settings import CameraSettings

TOL_S = 0.005
PLAYBACK_TOL_S = 1e-5  # s: capture times as written to a recording and read back
FRAME_SPACING_TOL_S = 1e-3  # s: a video file's stream timestamps (millisecond resolution)


class ListSource(FrameSource):
    """Frames with given capture times, then the end (or, with ``hang``, silence until released)."""

    kind = "test list"

    def __init__(self, name, times, hang: threading.Event | None = None, paced: PlaybackClock | None = None):
        self.name, self.times, self.hang, self.k, self.paced = name, list(times), hang, 0, paced
        self.granted = {}
        if paced is not None:
            paced.set_origin(self.times[0])

    def read(self):
        if self.k >= len(self.times):
            if self.hang is not None:
                self.hang.wait(30.0)  # a camera that stopped delivering: blocks like a dead device
            return None
        t = self.times[self.k]
        if self.paced is not None:  # delivered at the camera's frame rate, as a device would
            t = self.paced.deliver_at(t)
        self.k += 1
        return Frame(self.name, self.k - 1, t, np.full((4, 4), self.k % 256, np.uint8))


def _recorded(left_times, right_times):
    """Two list sources on one non-real-time playback clock: paired in time order in one thread."""
    clock = PlaybackClock(realtime=False)
    left, right = ListSource("left", left_times), ListSource("right", right_times)
    left.clock = right.clock = clock
    return left, right


def test_pairs_by_timestamp_and_drops_out_of_tolerance_pairs():
    period = 1 / 30
    lt = [1.0 + k * period for k in range(10)]
    rt = [t + 0.001 for t in lt]
    rt[4] += 0.012  # exposed 13 ms after its left frame: out of sync
    del rt[7]  # one right frame lost
    stream = StereoStream(*_recorded(lt, rt), TOL_S, 1.0)
    pairs = [e for e in stream.events() if isinstance(e, StereoPair)]
    assert [p.left.index for p in pairs] == [0, 1, 2, 3, 5, 6, 8, 9]
    assert all(abs(p.skew_s) <= TOL_S for p in pairs)
    assert stream.stats.unpaired_frames == {"left": 2, "right": 1}
    assert stream.stats.dropped_pairs == 2


def test_a_silent_camera_is_reported_stale_by_name():
    release = threading.Event()
    times = [100.0 + k / 30 for k in range(5)]
    clock = PlaybackClock(realtime=True)
    left = ListSource("left", times + [100.0 + k / 30 for k in range(5, 400)], paced=clock)
    right = ListSource("right", times, hang=release, paced=clock)
    stream = StereoStream(left, right, TOL_S, 0.3)
    got = []
    try:
        for ev in stream.events():
            got.append(ev)
            if isinstance(ev, StaleCamera):
                break
            assert len(got) < 100, "no stale event"
    finally:
        release.set()
        clock.stop.set()
        stream.close()
    stale = got[-1]
    assert isinstance(stale, StaleCamera) and stale.camera == "right"
    assert "right camera delivered no frame" in stale.message
    assert stream.stats.stale_events["right"] == 1 and stream.stats.stale_events["left"] == 0
    assert stream.stats.pairs >= 1


def test_recording_plays_back_with_its_timestamps(tmp_path):
    rec = StereoRecorder(tmp_path / "rec")
    for k in range(6):
        t = 50.0 + k * 0.02
        img = np.full((30, 40), 10 * k, np.uint8)
        rec.write(Frame("left", k, t, img), Frame("right", k, t + 0.001, img + 1))
    rec.close()
    assert rec.written == 6
    left, right = open_recording(tmp_path / "rec", CameraSettings(), realtime=False)
    stream = StereoStream(left, right, TOL_S, 1.0)
    pairs = list(stream.events())
    assert len(pairs) == 6
    assert [int(p.left.image[0, 0]) for p in pairs] == [0, 10, 20, 30, 40, 50]
    dt = np.diff([p.left.capture_time_s for p in pairs])
    np.testing.assert_allclose(dt, 0.02, atol=PLAYBACK_TOL_S)  # the recorded spacing survives playback
    np.testing.assert_allclose([p.skew_s for p in pairs], 0.001, atol=PLAYBACK_TOL_S)
    with pytest.raises(CameraError, match="not empty"):
        StereoRecorder(tmp_path / "rec")


def test_one_stop_event_plays_a_recording_twice_and_closing_a_stream_leaves_it_unset(tmp_path):
    # closing a stream once set the caller's stop event, so a second playback with it gave nothing
    rec = StereoRecorder(tmp_path / "rec")
    for k in range(5):
        t = 10.0 + k * 0.02
        img = np.zeros((8, 8), np.uint8)
        rec.write(Frame("left", k, t, img), Frame("right", k, t, img))
    rec.close()
    stop = threading.Event()
    for realtime in (True, True, False):  # reader threads (real time) and the merged playback
        left, right = open_recording(tmp_path / "rec", CameraSettings(), realtime=realtime, stop=stop)
        stream = StereoStream(left, right, TOL_S, 1.0, stop=stop)
        pairs = [e for e in stream.events() if isinstance(e, StereoPair)]
        stream.close()
        assert len(pairs) >= 1 and not stop.is_set()
    left, right = open_recording(tmp_path / "rec", CameraSettings(), realtime=True, stop=stop)
    stream = StereoStream(left, right, TOL_S, 1.0, stop=stop)
    stop.set()  # the caller's stop still ends a stream
    assert list(stream.events()) == []
    stream.close()


def test_recorded_frames_are_raw_and_come_back_bit_exact_grey_and_colour(tmp_path):
    rng = np.random.default_rng(0)
    grey = rng.integers(0, 256, (30, 40), dtype=np.uint8)
    colour = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
    rec = StereoRecorder(tmp_path / "rec")
    rec.write(Frame("left", 0, 1.0, grey), Frame("right", 0, 1.0, colour))
    rec.close()
    assert [p.name for p in sorted((tmp_path / "rec" / "left").glob("0*"))] == ["000000.pgm"]
    assert [p.name for p in sorted((tmp_path / "rec" / "right").glob("0*"))] == ["000000.ppm"]
    left, right = open_recording(tmp_path / "rec", CameraSettings(), realtime=False)
    (pair,) = list(StereoStream(left, right, TOL_S, 1.0).events())
    np.testing.assert_array_equal(pair.left.image, grey)  # lossless: the recording is what was tracked
    np.testing.assert_array_equal(pair.right.image, colour)


def test_bad_sources_are_refused_with_the_camera_named(tmp_path):
    clock = PlaybackClock(realtime=False)
    with pytest.raises(CameraError, match="left camera: 'nowhere' is no device"):
        open_source("nowhere", "left", CameraSettings(), clock)
    (tmp_path / "empty").mkdir()
    with pytest.raises(CameraError, match="right camera: no images"):
        open_source(str(tmp_path / "empty"), "right", CameraSettings(), clock)
    d = tmp_path / "bad"
    d.mkdir()
    cv2.imwrite(str(d / "a.png"), np.zeros((4, 4), np.uint8))
    (d / "timestamps.csv").write_text("file,capture_time_s,index\na.png,notanumber,0\n")
    with pytest.raises(CameraError, match="line 2"):
        ImageFolderSource(d, "left", 30.0, clock)
    (d / "timestamps.csv").unlink()
    (d / "b.png").write_bytes(b"not a png")
    src = ImageFolderSource(d, "left", 30.0, clock)
    src.read()
    with pytest.raises(CameraError, match="left camera: .*b.png is not a readable"):
        src.read()
    with pytest.raises(CameraError, match="cannot open device"):
        open_source("/dev/video-none", "left", CameraSettings(), clock)


def test_video_file_source_uses_stream_timestamps(tmp_path):
    path = tmp_path / "cam.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    if not w.isOpened():
        pytest.skip("no MJPG writer in this OpenCV build")
    for k in range(10):
        w.write(np.full((48, 64, 3), 20 * k, np.uint8))
    w.release()
    src = VideoFileSource(path, "left", PlaybackClock(realtime=False))
    frames = []
    while (f := src.read()) is not None:
        frames.append(f)
    src.close()
    assert len(frames) == 10 and src.granted["fps"] == pytest.approx(25.0)
    np.testing.assert_allclose(np.diff([f.capture_time_s for f in frames]), 0.04, atol=FRAME_SPACING_TOL_S)


class _FakeCapture:
    """cv2.VideoCapture stand-in: grants 640 x 480 at 25 fps whatever is asked; stops after 2 frames."""

    def __init__(self, device, backend):
        self.props, self.asked, self.frames = {}, {}, 0

    def isOpened(self):
        return True

    def set(self, prop, value):
        self.asked[prop] = value
        return True

    def get(self, prop):
        return {
            cv2.CAP_PROP_FRAME_WIDTH: 640,
            cv2.CAP_PROP_FRAME_HEIGHT: 480,
            cv2.CAP_PROP_FPS: 25.0,
            cv2.CAP_PROP_EXPOSURE: 50.0,
            cv2.CAP_PROP_POS_MSEC: -1.0,
        }.get(prop, 0.0)

    def grab(self):
        self.frames += 1
        return self.frames <= 2

    def retrieve(self):
        return True, np.zeros((480, 640, 3), np.uint8)

    def release(self):
        pass


def test_device_settings_requested_granted_reported_and_a_dead_device_named(monkeypatch):
    monkeypatch.setattr(cv2, "VideoCapture", _FakeCapture)
    settings = CameraSettings(width_px=1280, height_px=960, fps=60.0, exposure_us=4000.0)
    src = open_source("/dev/video7", "left", settings, PlaybackClock(realtime=False))
    assert src.cap.asked[cv2.CAP_PROP_FRAME_WIDTH] == 1280 and src.cap.asked[cv2.CAP_PROP_FPS] == 60.0
    assert src.cap.asked[cv2.CAP_PROP_EXPOSURE] == pytest.approx(40.0)  # V4L2 units of 100 us
    assert src.granted == {"width": 640, "height": 480, "fps": 25.0, "exposure_us": 5000.0}
    assert "left camera: device" in src.describe() and "width 640" in src.describe()
    assert src.mismatches() == [
        "left camera granted width 640, asked 1280",
        "left camera granted height 480, asked 960",
        "left camera granted fps 25, asked 60",
        "left camera granted exposure_us 5000, asked 4000",
    ]
    assert src.read().image.shape == (480, 640, 3)
    src.read()
    with pytest.raises(CameraError, match="left camera: device '/dev/video7' delivered no frame"):
        src.read()
