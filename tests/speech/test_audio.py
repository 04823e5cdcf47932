import numpy as np
import pytest
import scipy.io.wavfile

from speech.audio import AudioFormatError, preprocess, read_wav, to_pcm16, write_wav

RATE_HZ = 16000


def _tone_power_db(x: np.ndarray, rate: int, f_hz: float) -> float:
    spec = np.abs(np.fft.rfft(x * np.hanning(x.size))) ** 2
    freqs = np.fft.rfftfreq(x.size, 1 / rate)
    band = np.abs(freqs - f_hz) < 50
    return float(10 * np.log10(spec[band].sum() + 1e-20))


def test_stereo_44k_file_becomes_16k_mono(tmp_path, settings):
    t = np.arange(44100) / 44100
    left = 0.3 * np.sin(2 * np.pi * 440 * t)
    stereo = np.stack([left, left], axis=1)
    path = tmp_path / "s.wav"
    scipy.io.wavfile.write(path, 44100, (stereo * 32767).astype(np.int16))
    x = read_wav(path, settings.audio)
    assert x.dtype == np.float32 and x.ndim == 1
    assert abs(x.size - RATE_HZ) <= 2  # one second, +-2 samples of resampler edge
    # amplitude of the 440 Hz tone kept within 0.5 dB (RMS 0.3/sqrt2)
    assert abs(20 * np.log10(np.sqrt(np.mean(x[1000:-1000] ** 2)) / (0.3 / np.sqrt(2)))) < 0.5


def test_antialiasing_removes_tone_above_new_nyquist(settings):
    # a 10 kHz tone at 48 kHz would fold to 6 kHz at 16 kHz without the low-pass
    t = np.arange(48000) / 48000
    alias = preprocess(0.5 * np.sin(2 * np.pi * 10000 * t), 48000, settings.audio)
    ref = preprocess(0.5 * np.sin(2 * np.pi * 1000 * t), 48000, settings.audio)
    assert _tone_power_db(ref, RATE_HZ, 1000) - _tone_power_db(alias, RATE_HZ, 6000) > 60.0  # dB


def test_digital_silence_gets_the_noise_floor(settings):
    x = preprocess(np.zeros(16000), 16000, settings.audio)
    rms_db = 20 * np.log10(np.sqrt(np.mean(x.astype(np.float64) ** 2)))
    assert abs(rms_db - settings.audio.noise_floor_dbfs) < 1.0  # dB


@pytest.mark.parametrize(
    "content, match",
    [
        (b"", "not a readable WAV"),
        (b"RIFF\x10\x00\x00\x00WAVEjunkjunkjunk", "not a readable WAV"),
        (b"this is not audio at all, just text" * 10, "not a readable WAV"),
    ],
)
def test_corrupt_files_are_clear_errors(tmp_path, settings, content, match):
    path = tmp_path / "bad.wav"
    path.write_bytes(content)
    with pytest.raises(AudioFormatError, match=match):
        read_wav(path, settings.audio)


def test_missing_file_and_nan_samples(tmp_path, settings):
    with pytest.raises(AudioFormatError, match="cannot open"):
        read_wav(tmp_path / "nope.wav", settings.audio)
    path = tmp_path / "nan.wav"
    data = np.zeros(1600, dtype=np.float32)
    data[10] = np.nan
    scipy.io.wavfile.write(path, 16000, data)
    with pytest.raises(AudioFormatError, match="NaN"):
        read_wav(path, settings.audio)


def test_too_short_and_empty(tmp_path, settings):
    path = tmp_path / "short.wav"
    scipy.io.wavfile.write(path, 16000, np.zeros(10, dtype=np.int16))
    with pytest.raises(AudioFormatError, match="need >= 10 ms"):
        read_wav(path, settings.audio)


def test_round_trip_and_pcm(tmp_path, settings):
    x = (0.2 * np.sin(np.arange(8000) / 5)).astype(np.float32)
    write_wav(tmp_path / "x.wav", x, 16000)
    y = read_wav(tmp_path / "x.wav", settings.audio)
    # full scale: the -50 dBFS floor (RMS 0.003) peaks near 0.013 over 7600 samples, plus filter ripple
    assert np.max(np.abs(y[200:-200] - x[200:-200])) < 0.025
    assert len(to_pcm16(x)) == 2 * x.size


def test_truncated_file_is_an_error(tmp_path, settings):
    path = tmp_path / "t.wav"
    scipy.io.wavfile.write(path, 16000, np.zeros(16000, dtype=np.int16))
    path.write_bytes(path.read_bytes()[:20000])  # cut the data chunk short of its header length
    with pytest.raises(AudioFormatError, match="truncated"):
        read_wav(path, settings.audio)
