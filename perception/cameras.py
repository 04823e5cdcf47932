"""Camera sources for stereo tracking: devices, video files, image folders and recordings.

A source delivers :class:`Frame` objects carrying the capture time (wall
clock, ``time.time()`` seconds, the clock of the live registration messages
and of the breathing filter).  :class:`StereoStream` reads both cameras in
their own threads and pairs left and right frames by capture time: a frame
with no partner within ``pair_tolerance_ms`` is dropped and counted, never
triangulated.  A camera that delivers nothing for ``stale_after_s`` is a
stale input, reported by name (and nothing is paired, so nothing is
published: the service's staleness stop covers a moving arm).

Sources (``open_source``):
  * a V4L2 device: an index ("0") or a path ("/dev/video2"), through cv2.VideoCapture;
    the settings of [perception.cameras] are requested and what the device granted is reported;
  * a video file: stream timestamps (CAP_PROP_POS_MSEC);
  * a folder of images: sorted by name, timestamps from ``timestamps.csv`` (written by
    :class:`StereoRecorder`) or, without it, one frame per 1/fps.
Folders and files play back in real time (``realtime=True``, re-stamped onto the wall
clock from a start shared by both cameras) or as fast as they are read.

A recording (``rtctl track --record DIR``) is ``DIR/left`` and ``DIR/right``, each
with raw frames (PGM grey / PPM colour: nothing to decode at playback, written at disk speed)
and a ``timestamps.csv`` (file, capture_time_s, index).
"""

from __future__ import annotations

import collections
import csv
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
TIMESTAMPS_FILE = "timestamps.csv"
_MAX_PENDING_FRAMES = 8  # per camera: older unpaired frames are dropped (a camera far behind the other)


class CameraError(RuntimeError):
    """A camera source that cannot be opened or read; the message names the camera."""


@dataclass(frozen=True, eq=False)
class Frame:
    """One image from one camera."""

    camera: str  # "left" / "right"
    index: int  # frame counter of the source, from 0
    capture_time_s: float  # wall clock (time.time()) when the image was exposed
    image: np.ndarray  # grey (h, w) or BGR (h, w, 3) uint8


@dataclass(frozen=True, eq=False)
class StereoPair:
    left: Frame
    right: Frame

    @property
    def capture_time_s(self) -> float:
        return 0.5 * (self.left.capture_time_s + self.right.capture_time_s)

    @property
    def skew_s(self) -> float:
        return self.right.capture_time_s - self.left.capture_time_s


@dataclass(frozen=True)
class StaleCamera:
    """A camera silent for longer than ``stale_after_s`` (emitted once per silence)."""

    camera: str
    silent_s: float

    @property
    def message(self) -> str:
        return f"{self.camera} camera delivered no frame for {self.silent_s:.2f} s: stale input"


@dataclass
class StreamStats:
    pairs: int = 0
    frames: dict = field(default_factory=lambda: {"left": 0, "right": 0})
    unpaired_frames: dict = field(default_factory=lambda: {"left": 0, "right": 0})  # no partner in tolerance
    stale_events: dict = field(default_factory=lambda: {"left": 0, "right": 0})
    max_paired_skew_s: float = 0.0
    skipped_pairs: int = 0  # paired but not tracked: a newer pair was already waiting (live sources)

    @property
    def dropped_pairs(self) -> int:
        """Pairs lost to an out-of-tolerance or missing partner."""
        return max(self.unpaired_frames["left"], self.unpaired_frames["right"])

    def to_json(self) -> dict:
        return {
            "pairs": self.pairs,
            "frames": dict(self.frames),
            "unpaired_frames": dict(self.unpaired_frames),
            "dropped_pairs": self.dropped_pairs,
            "stale_events": dict(self.stale_events),
            "max_paired_skew_ms": self.max_paired_skew_s * 1000.0,
            "skipped_pairs": self.skipped_pairs,
        }


# ---------------------------------------------------------------------- sources
class PlaybackClock:
    """Shared by the two cameras of a recording: recorded times -> wall clock from one start."""

    def __init__(self, realtime: bool, stop: threading.Event | None = None):
        self.realtime = realtime
        self.stop = stop or threading.Event()
        self._lock = threading.Lock()
        self._wall0: float | None = None
        self._rec0: float | None = None

    def set_origin(self, recorded_t0_s: float) -> None:
        """The earliest recorded time of all cameras (call before playing)."""
        with self._lock:
            self._rec0 = recorded_t0_s if self._rec0 is None else min(self._rec0, recorded_t0_s)

    def recorded_time(self, wall_s: float) -> float:
        """The recorded time shown at wall-clock ``wall_s`` (after the first frame was delivered)."""
        if self._wall0 is None:
            raise RuntimeError("playback has not started")
        return (self._rec0 or 0.0) + (wall_s - self._wall0)

    def overdue(self, recorded_s: float) -> bool:
        """In real time: the recorded frame's moment has passed (a camera would have overwritten it)."""
        with self._lock:
            if not self.realtime or self._wall0 is None:
                return False
            return self._wall0 + (recorded_s - (self._rec0 or 0.0)) <= time.time()

    def deliver_at(self, recorded_s: float) -> float:
        """Wall-clock capture time of a recorded frame; in real time, wait until then."""
        with self._lock:
            if self._wall0 is None:
                self._wall0 = time.time()
            wall = self._wall0 + (recorded_s - (self._rec0 or 0.0))
        if self.realtime:
            delay = wall - time.time()
            if delay > 0:
                self.stop.wait(delay)  # pacing to the recorded frame rate, interruptible
        return wall


class FrameSource:
    """Base: ``read()`` blocks for the next frame, None at the end of a finite source."""

    name = "camera"
    kind = "source"
    granted: dict

    def read(self) -> Frame | None:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def describe(self) -> str:
        g = ", ".join(f"{k} {v}" for k, v in self.granted.items())
        return f"{self.name} camera: {self.kind}" + (f" ({g})" if g else "")


def _read_timestamps(folder: Path) -> dict[str, float]:
    path = folder / TIMESTAMPS_FILE
    if not path.is_file():
        return {}
    out = {}
    with path.open(newline="") as fh:
        for k, row in enumerate(csv.DictReader(fh)):
            try:
                t = float(row["capture_time_s"])
                name = row["file"]
            except (KeyError, TypeError, ValueError):
                raise CameraError(f"{path}: line {k + 2} is not 'file,capture_time_s,index'") from None
            if not math.isfinite(t):
                raise CameraError(f"{path}: line {k + 2} has a non-finite capture time")
            out[name] = t
    return out


class ImageFolderSource(FrameSource):
    """Images of a folder in name order; capture times from timestamps.csv, else 1/fps apart."""

    kind = "image folder"

    def __init__(self, folder, name: str, fps: float, clock: PlaybackClock):
        self.folder = Path(folder)
        self.name = name
        self.files = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise CameraError(f"{name} camera: no images in {self.folder}")
        stamps = _read_timestamps(self.folder)
        if stamps:
            missing = [p.name for p in self.files if p.name not in stamps]
            if missing:
                raise CameraError(
                    f"{name} camera: {missing[0]} has no line in {self.folder / TIMESTAMPS_FILE}"
                )
            self.times_s = [stamps[p.name] for p in self.files]
            if any(b <= a for a, b in zip(self.times_s, self.times_s[1:], strict=False)):
                raise CameraError(f"{name} camera: capture times in {TIMESTAMPS_FILE} are not increasing")
        else:
            self.times_s = [k / fps for k in range(len(self.files))]
        self.clock = clock
        clock.set_origin(self.times_s[0])
        self._next = 0
        self.skipped_late = 0  # real-time playback: frames already overdue when the reader got to them
        self.granted = {"frames": len(self.files), "timestamps": "recorded" if stamps else f"1/{fps:g} s"}

    def read(self) -> Frame | None:
        import cv2

        k = self._next
        if k >= len(self.files):
            return None
        # real time and behind (a slow disk or decoder): skip to the newest frame already due, as a
        # camera's driver overwrites the buffers nobody read; the frames keep their capture times
        while k + 1 < len(self.files) and self.clock.overdue(self.times_s[k + 1]):
            k += 1
            self.skipped_late += 1
        self._next = k + 1
        path = self.files[k]
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None or image.dtype != np.uint8 or image.ndim not in (2, 3):
            raise CameraError(f"{self.name} camera: {path} is not a readable 8-bit image")
        if image.ndim == 3 and image.shape[2] == 4:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
        return Frame(self.name, k, self.clock.deliver_at(self.times_s[k]), image)


class VideoFileSource(FrameSource):
    """A video file; capture times from the stream's timestamps."""

    kind = "video file"

    def __init__(self, path, name: str, clock: PlaybackClock):
        import cv2

        self.path = str(path)
        self.name = name
        self.cap = cv2.VideoCapture(self.path)
        if not self.cap.isOpened():
            raise CameraError(f"{name} camera: cannot open video file {self.path}")
        self.clock = clock
        clock.set_origin(0.0)
        self._index = 0
        self.fps = float(self.cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.granted = {
            "width": int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            "height": int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
            "fps": round(self.fps, 3),
        }

    def read(self) -> Frame | None:
        import cv2

        ok, image = self.cap.read()
        if not ok:
            return None
        pos_s = float(self.cap.get(cv2.CAP_PROP_POS_MSEC)) / 1000.0
        if not math.isfinite(pos_s) or (self._index > 0 and pos_s <= 0):
            pos_s = self._index / (self.fps or 30.0)
        k = self._index
        self._index += 1
        return Frame(self.name, k, self.clock.deliver_at(pos_s), image)

    def close(self) -> None:
        self.cap.release()


class DeviceSource(FrameSource):
    """A live camera through cv2.VideoCapture (V4L2 on Linux)."""

    kind = "device"

    def __init__(self, device, name: str, settings):
        import cv2

        self.name = name
        self.device = device
        backend = cv2.CAP_V4L2 if hasattr(cv2, "CAP_V4L2") else cv2.CAP_ANY
        self.cap = cv2.VideoCapture(device, backend)
        if not self.cap.isOpened():
            raise CameraError(f"{name} camera: cannot open device {device!r}")
        want = {}
        if settings.width_px:
            want[cv2.CAP_PROP_FRAME_WIDTH] = settings.width_px
        if settings.height_px:
            want[cv2.CAP_PROP_FRAME_HEIGHT] = settings.height_px
        want[cv2.CAP_PROP_FPS] = settings.fps
        if settings.exposure_us > 0:
            # V4L2 manual exposure: auto-exposure mode 1 = manual; CAP_PROP_EXPOSURE in 100 us units
            self.cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)
            want[cv2.CAP_PROP_EXPOSURE] = settings.exposure_us / 100.0
        for prop, value in want.items():
            self.cap.set(prop, value)
        self.granted = {
            "width": int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            "height": int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
            "fps": round(float(self.cap.get(cv2.CAP_PROP_FPS)), 3),
            "exposure_us": round(float(self.cap.get(cv2.CAP_PROP_EXPOSURE)) * 100.0, 1)
            if settings.exposure_us > 0
            else "auto",
        }
        self.requested = {
            "width": settings.width_px or "default",
            "height": settings.height_px or "default",
            "fps": settings.fps,
            "exposure_us": settings.exposure_us or "auto",
        }
        self._index = 0

    def mismatches(self) -> list[str]:
        """Sentences for each setting the device did not grant as asked (tracking figures depend on them)."""
        out = []
        for key in ("width", "height", "fps", "exposure_us"):
            want, got = self.requested[key], self.granted[key]
            if (
                isinstance(want, (int, float))
                and isinstance(got, (int, float))
                and abs(want - got) > 0.01 * want
            ):
                out.append(f"{self.name} camera granted {key} {got:g}, asked {want:g}")
        return out

    def read(self) -> Frame | None:
        import cv2

        if not self.cap.grab():
            raise CameraError(f"{self.name} camera: device {self.device!r} delivered no frame")
        wall, mono = time.time(), time.monotonic()
        # V4L2 reports the driver's buffer timestamp (CLOCK_MONOTONIC, ms): the exposure, not our read
        buf_ms = float(self.cap.get(cv2.CAP_PROP_POS_MSEC))
        age = mono - buf_ms / 1000.0
        captured = wall - age if 0.0 <= age < 1.0 else wall
        ok, image = self.cap.retrieve()
        if not ok or image is None:
            raise CameraError(f"{self.name} camera: device {self.device!r} returned an empty frame")
        k = self._index
        self._index += 1
        return Frame(self.name, k, captured, image)

    def close(self) -> None:
        self.cap.release()


def open_source(spec: str, name: str, settings, clock: PlaybackClock) -> FrameSource:
    """A source from its command-line spelling: device index or /dev path, video file, image folder."""
    s = str(spec)
    if s.isdigit():
        return DeviceSource(int(s), name, settings)
    p = Path(s)
    if s.startswith("/dev/"):
        return DeviceSource(s, name, settings)
    if p.is_dir():
        return ImageFolderSource(p, name, settings.fps, clock)
    if p.is_file():
        return VideoFileSource(p, name, clock)
    raise CameraError(f"{name} camera: {spec!r} is no device index, /dev path, video file or image folder")


# ---------------------------------------------------------------------- pairing
_END = object()


class _StreamStop:
    """Set when the caller's ``stop`` is set or the stream is closed; closing never sets the caller's
    event (the caller may play another recording with it, or share it with other work)."""

    _SLICE_S = 0.05  # how soon a wait notices the other of the two events

    def __init__(self, outer: threading.Event | None) -> None:
        self.outer = outer
        self.own = threading.Event()

    def is_set(self) -> bool:
        return self.own.is_set() or (self.outer is not None and self.outer.is_set())

    def set(self) -> None:
        self.own.set()

    def wait(self, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while not self.is_set():
            left = end - time.monotonic()
            if left <= 0:
                return False
            self.own.wait(min(left, self._SLICE_S))
        return True


class StereoStream:
    """Both cameras read in their own threads, paired by capture time.

    Iterate :meth:`events` for :class:`StereoPair` and :class:`StaleCamera`
    items; the iteration ends when a finite source ends, ``stop`` is set or the stream is closed
    (:meth:`close` ends this stream only: the caller's ``stop`` stays as it is).
    ``monotonic`` (arrival clock for staleness) can be replaced in tests.
    """

    def __init__(
        self,
        left: FrameSource,
        right: FrameSource,
        pair_tolerance_s: float,
        stale_after_s: float,
        stop: threading.Event | None = None,
        monotonic=time.monotonic,
    ):
        if not pair_tolerance_s > 0 or not stale_after_s > 0:
            raise ValueError("pair tolerance and staleness time must be positive")
        self.sources = {"left": left, "right": right}
        self.tolerance_s = float(pair_tolerance_s)
        self.stale_after_s = float(stale_after_s)
        self.stop = _StreamStop(stop)
        self.stats = StreamStats()
        self.errors: list[str] = []
        self._q: queue.Queue = queue.Queue(maxsize=64)
        self._threads: list[threading.Thread] = []
        self._monotonic = monotonic
        self._delivered: dict[str, float] = {}  # reader threads: when each camera last delivered a frame

    def _reader(self, name: str) -> None:
        src = self.sources[name]
        while not self.stop.is_set():
            try:
                frame = src.read()
            except CameraError as exc:
                self._put((name, exc))
                self.stop.wait(0.05)  # a failing device: retry at 20 Hz, staleness reports the silence
                continue
            except Exception as exc:  # a broken source must not kill the stream silently
                self._put((name, CameraError(f"{name} camera: {exc}")))
                break
            if frame is None:
                break
            # staleness is the camera's silence, not the tracker's: stamped here, before any queueing
            self._delivered[name] = self._monotonic()
            self._put((name, frame))
        self._put((name, _END))

    def _put(self, item) -> None:
        while not self.stop.is_set():
            try:
                self._q.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def start(self) -> StereoStream:
        for name in self.sources:
            th = threading.Thread(target=self._reader, args=(name,), name=f"camera-{name}", daemon=True)
            th.start()
            self._threads.append(th)
        return self

    def close(self) -> None:
        self.stop.set()
        while True:  # unblock readers waiting on a full queue
            try:
                self._q.get_nowait()
            except queue.Empty:
                break
        for th in self._threads:
            th.join(2.0)
        for src in self.sources.values():
            src.close()

    def _playback_only(self) -> bool:
        """Both sources are recordings played as fast as read: merged in one thread, in time order."""
        return all(
            isinstance(getattr(s, "clock", None), PlaybackClock) and not s.clock.realtime
            for s in self.sources.values()
        )

    def _events_merged(self):
        pending = {"left": collections.deque(), "right": collections.deque()}
        nxt = {c: self.sources[c].read() for c in ("left", "right")}
        while not self.stop.is_set() and all(f is not None for f in nxt.values()):
            cam = min(nxt, key=lambda c: nxt[c].capture_time_s)
            pending[cam].append(nxt[cam])
            self.stats.frames[cam] += 1
            nxt[cam] = self.sources[cam].read()
            yield from self._pair(pending)
        for cam in ("left", "right"):
            if nxt[cam] is not None:
                pending[cam].append(nxt[cam])
                self.stats.frames[cam] += 1
        yield from self._pair(pending)

    def events(self):
        """Yield StereoPair and StaleCamera items until a source ends or ``stop`` is set."""
        if self._playback_only():
            yield from self._events_merged()
            return
        if not self._threads:
            self.start()
        pending = {"left": collections.deque(), "right": collections.deque()}
        now = self._monotonic()
        last_arrival = {"left": now, "right": now}
        stale = {"left": False, "right": False}
        ended: set[str] = set()
        poll_s = min(0.05, self.stale_after_s / 4)
        while not self.stop.is_set():
            try:
                name, item = self._q.get(timeout=poll_s)
            except queue.Empty:
                name, item = None, None
            now = self._monotonic()
            if item is _END:
                ended.add(name)
            elif isinstance(item, CameraError):
                self.errors.append(str(item))
                log.warning("%s", item)
            elif item is not None:
                self.stats.frames[name] += 1
                last_arrival[name] = now
                if stale[name]:
                    log.warning("%s camera delivers again", name)
                    stale[name] = False
                pending[name].append(item)
                while len(pending[name]) > _MAX_PENDING_FRAMES:
                    pending[name].popleft()
                    self.stats.unpaired_frames[name] += 1
            for cam in ("left", "right"):
                silent = now - max(last_arrival[cam], self._delivered.get(cam, -math.inf))
                if cam not in ended and not stale[cam] and silent > self.stale_after_s:
                    stale[cam] = True
                    self.stats.stale_events[cam] += 1
                    ev = StaleCamera(cam, silent)
                    log.warning("%s", ev.message)
                    yield ev
            if not self._q.empty():
                continue  # read everything waiting before pairing: only the newest pair is worth tracking
            ready = list(self._pair(pending))
            if ready:
                self.stats.skipped_pairs += (
                    len(ready) - 1
                )  # tracking slower than the cameras: older pairs skipped
                yield ready[-1]
            if ended and all(not pending[c] for c in ended):
                break  # a finite source is exhausted: no partner can come any more
            if ended == {"left", "right"}:
                break

    def _pair(self, pending):
        left, right = pending["left"], pending["right"]
        while left and right:
            dt = left[0].capture_time_s - right[0].capture_time_s
            if abs(dt) <= self.tolerance_s:
                pair = StereoPair(left.popleft(), right.popleft())
                self.stats.pairs += 1
                self.stats.max_paired_skew_s = max(self.stats.max_paired_skew_s, abs(dt))
                yield pair
            elif dt < 0:  # the left frame is older than every right frame still to come: no partner
                left.popleft()
                self.stats.unpaired_frames["left"] += 1
            else:
                right.popleft()
                self.stats.unpaired_frames["right"] += 1


# ---------------------------------------------------------------------- recording
class StereoRecorder:
    """Save timestamped pairs to ``DIR/left`` and ``DIR/right`` (raw PGM / PPM + timestamps.csv), in a thread.

    Raw frames: a 1.2 MP noisy PNG took ~0.2 s to compress on a loaded machine and its decoding costs
    the playback ~10 ms per frame; PGM writes and reads at disk speed for about the same size.

    A pair that finds the writer queue full is not saved and counted in ``skipped``
    (disk slower than the cameras); tracking never waits for the disk.
    """

    def __init__(self, folder, queue_pairs: int = 64):
        self.folder = Path(folder)
        self.written = 0
        self.skipped = 0
        self._files = {}
        self._writers = {}
        for cam in ("left", "right"):
            d = self.folder / cam
            d.mkdir(parents=True, exist_ok=True)
            if any(d.iterdir()):
                raise CameraError(f"recording folder {d} is not empty: choose a new folder")
            fh = (d / TIMESTAMPS_FILE).open("w", newline="")
            self._files[cam] = fh
            w = csv.writer(fh)
            w.writerow(["file", "capture_time_s", "index"])
            self._writers[cam] = w
        self._q: queue.Queue = queue.Queue(maxsize=queue_pairs)
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    def write(self, left: Frame, right: Frame) -> None:
        try:
            self._q.put_nowait((left, right))
        except queue.Full:
            self.skipped += 1

    def _run(self) -> None:
        import cv2

        while True:
            item = self._q.get()
            if item is None:
                return
            k = self.written
            for frame in item:
                name = f"{k:06d}{'.pgm' if frame.image.ndim == 2 else '.ppm'}"
                cv2.imwrite(str(self.folder / frame.camera / name), frame.image)
                self._writers[frame.camera].writerow([name, f"{frame.capture_time_s:.6f}", frame.index])
            self.written += 1

    def close(self) -> None:
        self._q.put(None)
        self._thread.join(30.0)
        for fh in self._files.values():
            fh.close()


def open_recording(folder, settings, realtime: bool, stop: threading.Event | None = None):
    """(left, right) sources of a folder written by :class:`StereoRecorder`, on one playback clock."""
    folder = Path(folder)
    for cam in ("left", "right"):
        if not (folder / cam).is_dir():
            raise CameraError(f"{folder} is not a recording: {cam}/ is missing")
    clock = PlaybackClock(realtime, stop)
    return (
        ImageFolderSource(folder / "left", "left", settings.fps, clock),
        ImageFolderSource(folder / "right", "right", settings.fps, clock),
    )
