"""Audio input: WAV files and the live microphone, as 16 kHz mono float32.

Preprocessing (the paper's section 2.3.3): mix to mono, anti-aliasing
low-pass, resample with :func:`scipy.signal.resample_poly` (its own FIR
anti-aliasing), and a low noise floor so that digital silence never reaches
pocketsphinx.  Samples are float32 in [-1, 1] (full scale = 1.0).
"""

from __future__ import annotations

import io
import logging
import math
import queue
import warnings
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path

import numpy as np
import scipy.io.wavfile
import scipy.signal

from speech.settings import AudioSettings

log = logging.getLogger(__name__)


class AudioFormatError(ValueError):
    """Audio that cannot be read or is not usable (corrupt, empty, NaN, unsupported encoding)."""


def _to_float(data: np.ndarray, source: str) -> np.ndarray:
    if data.dtype == np.uint8:  # 8-bit WAV is unsigned
        return (data.astype(np.float32) - 128.0) / 128.0
    if data.dtype == np.int16:
        return data.astype(np.float32) / 32768.0
    if data.dtype == np.int32:
        return (data.astype(np.float64) / 2147483648.0).astype(np.float32)
    if data.dtype in (np.float32, np.float64):
        out = data.astype(np.float32)
        if not np.all(np.isfinite(out)):
            raise AudioFormatError(f"{source}: float samples contain NaN or infinity")
        return out
    raise AudioFormatError(f"{source}: unsupported sample type {data.dtype}")


def read_wav(path: str | Path | bytes, settings: AudioSettings) -> np.ndarray:
    """Read a WAV file (path or bytes) as preprocessed mono float32 at ``settings.sample_rate_hz``.

    Returns
    -------
    (n,) float32, full scale 1.0

    Raises
    ------
    AudioFormatError
        missing, corrupt or truncated file, unsupported encoding, no samples, non-finite samples.
    """
    source = "<bytes>" if isinstance(path, (bytes, bytearray)) else str(path)
    try:
        fh = io.BytesIO(path) if isinstance(path, (bytes, bytearray)) else open(path, "rb")
    except OSError as exc:
        raise AudioFormatError(f"{source}: cannot open: {exc.strerror or exc}") from None
    with fh:
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", scipy.io.wavfile.WavFileWarning)
                rate, data = scipy.io.wavfile.read(fh)
        except Exception as exc:  # scipy's parser raises assorted types on malformed headers (even NameError)
            raise AudioFormatError(f"{source}: not a readable WAV file ({exc})") from None
    for w in caught:  # unknown chunks are harmless; a file shorter than its header says is not
        if "EOF" in str(w.message):
            raise AudioFormatError(f"{source}: truncated WAV file ({w.message})")
    if data.size == 0:
        raise AudioFormatError(f"{source}: WAV file has no samples")
    if data.ndim > 2:
        raise AudioFormatError(f"{source}: unexpected sample array shape {data.shape}")
    x = _to_float(data, source)
    if x.ndim == 2:
        x = x.mean(axis=1)  # mono: average the channels
    return preprocess(x, int(rate), settings, source=source)


def read_audio(path: str | Path, settings: AudioSettings) -> np.ndarray:
    """Read a WAV or FLAC file (by content, not by name) as preprocessed mono float32 at the target rate.

    FLAC goes through soundfile (libsndfile); WAV through :func:`read_wav`.

    Raises
    ------
    AudioFormatError
        as :func:`read_wav`; for FLAC also a corrupt stream.
    """
    source = str(path)
    try:
        with open(path, "rb") as fh:
            magic = fh.read(4)
    except OSError as exc:
        raise AudioFormatError(f"{source}: cannot open: {exc.strerror or exc}") from None
    if magic != b"fLaC":
        return read_wav(path, settings)
    import soundfile

    try:
        data, rate = soundfile.read(source, dtype="float32", always_2d=True)
    except Exception as exc:  # libsndfile reports every malformed stream as one error type or another
        raise AudioFormatError(f"{source}: not a readable FLAC file ({exc})") from None
    if data.size == 0:
        raise AudioFormatError(f"{source}: FLAC file has no samples")
    return preprocess(data.mean(axis=1), int(rate), settings, source=source)


def write_wav(path: str | Path, samples: np.ndarray, sample_rate_hz: int) -> None:
    """Write float samples in [-1, 1] as 16-bit PCM mono."""
    pcm = np.clip(np.asarray(samples, dtype=np.float64), -1.0, 1.0)
    scipy.io.wavfile.write(str(path), int(sample_rate_hz), (pcm * 32767.0).astype(np.int16))


def antialias_sos(settings: AudioSettings, rate_hz: int) -> np.ndarray:
    """Butterworth low-pass (second-order sections) at ``antialias_cutoff_hz`` for audio at ``rate_hz``."""
    cutoff = min(settings.antialias_cutoff_hz, 0.45 * rate_hz)  # never at or above Nyquist
    return scipy.signal.butter(settings.antialias_order, cutoff, btype="low", fs=rate_hz, output="sos")


def noise_floor(n: int, settings: AudioSettings, seed: int = 0) -> np.ndarray:
    """White noise at ``noise_floor_dbfs`` RMS, (n,) float32 (deterministic for a seed)."""
    rms = 10.0 ** (settings.noise_floor_dbfs / 20.0)
    return (np.random.default_rng(seed).standard_normal(n) * rms).astype(np.float32)


def preprocess(x: np.ndarray, rate_hz: int, settings: AudioSettings, *, source: str = "audio") -> np.ndarray:
    """Mono float audio at ``rate_hz`` -> anti-aliased, resampled, floored float32 at the target rate."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1:
        raise AudioFormatError(f"{source}: expected mono samples of shape (n,), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise AudioFormatError(f"{source}: samples contain NaN or infinity")
    if not 4000 <= rate_hz <= 384000:
        raise AudioFormatError(f"{source}: sample rate {rate_hz} Hz is outside 4000..384000 Hz")
    target = settings.sample_rate_hz
    if x.size < 0.01 * rate_hz:
        raise AudioFormatError(
            f"{source}: only {x.size} samples ({x.size / rate_hz * 1000:.1f} ms); need >= 10 ms"
        )
    # the paper's anti-aliasing low-pass; zero phase on whole files so word timing does not shift
    x = scipy.signal.sosfiltfilt(antialias_sos(settings, rate_hz), x) if x.size > 64 else x
    if rate_hz != target:
        frac = Fraction(target, rate_hz).limit_denominator(1000)
        x = scipy.signal.resample_poly(x, frac.numerator, frac.denominator)
    y = x.astype(np.float32) + noise_floor(x.size, settings)
    return np.clip(y, -1.0, 1.0)


def to_pcm16(x: np.ndarray) -> bytes:
    """float32 [-1, 1] -> little-endian 16-bit PCM bytes (what pocketsphinx eats)."""
    return (np.clip(x, -1.0, 1.0) * 32767.0).astype("<i2").tobytes()


class MicrophoneSource:
    """Live microphone via sounddevice (PortAudio): yields preprocessed blocks of ``block_ms``.

    The low-pass is causal here (state kept between blocks); the device is
    opened at the target rate when it supports it, else at its default rate
    and resampled per block.
    """

    def __init__(self, settings: AudioSettings):
        self.settings = settings
        self._queue: queue.Queue[np.ndarray] = queue.Queue(maxsize=500)
        self._stream = None
        self._overflows = 0

    def _callback(self, indata, frames, time_info, status) -> None:
        if status:
            self._overflows += 1
        try:
            self._queue.put_nowait(indata[:, 0].copy())
        except queue.Full:  # consumer too slow: drop rather than block PortAudio's thread
            self._overflows += 1

    def blocks(self, stop_event=None) -> Iterator[np.ndarray]:
        """Yield (n,) float32 blocks at the target rate until ``stop_event`` is set."""
        try:
            import sounddevice as sd
        except OSError as exc:  # PortAudio missing
            raise RuntimeError(f"microphone input needs PortAudio (Debian: libportaudio2): {exc}") from None
        device = self.settings.device
        dev = int(device) if device.isdigit() else (device or None)
        target = self.settings.sample_rate_hz
        try:
            sd.check_input_settings(device=dev, samplerate=target, channels=1, dtype="float32")
            rate = target
        except Exception:  # device cannot run at 16 kHz: use its default rate and resample
            rate = int(sd.query_devices(dev, "input")["default_samplerate"])
        block = max(1, int(round(rate * self.settings.block_ms / 1000.0)))
        sos = antialias_sos(self.settings, rate)
        zi = scipy.signal.sosfilt_zi(sos) * 0.0
        frac = Fraction(target, rate).limit_denominator(1000)
        log.info("microphone %r at %d Hz, %d-sample blocks", device or "default", rate, block)
        with sd.InputStream(
            device=dev, samplerate=rate, channels=1, dtype="float32", blocksize=block, callback=self._callback
        ):
            k = 0
            while stop_event is None or not stop_event.is_set():
                try:
                    x = self._queue.get(timeout=0.2)
                except queue.Empty:
                    continue
                y, zi = scipy.signal.sosfilt(sos, x.astype(np.float64), zi=zi)
                if rate != target:
                    y = scipy.signal.resample_poly(y, frac.numerator, frac.denominator)
                k += 1
                yield (y.astype(np.float32) + noise_floor(y.size, self.settings, seed=k)).clip(-1, 1)


def duration_s(x: np.ndarray, rate_hz: int) -> float:
    return float(x.size) / float(rate_hz) if rate_hz > 0 else math.nan
