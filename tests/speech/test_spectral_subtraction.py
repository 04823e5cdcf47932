import numpy as np
import pytest
from pydantic import ValidationError

from speech.settings import SpectralSubtractionSettings
from speech.spectral_subtraction import SpectralSubtraction

RATE_HZ = 16000


def _snr_db(ref, est):
    return 10 * np.log10(np.sum(ref**2) / np.sum((ref - est) ** 2))


def _tone_in_noise(noise_rms: float, seed: int = 0):
    """Syllable-like tone bursts (250 ms, changing pitch, 100 ms gaps) after 0.5 s of noise (Eq 13)."""
    rng = np.random.default_rng(seed)
    t = np.arange(2 * RATE_HZ) / RATE_HZ
    syllable = ((t - 0.5) // 0.35).astype(int)
    voiced = (t > 0.5) & (((t - 0.5) % 0.35) < 0.25)
    freq = np.array([500.0, 800.0, 1200.0, 650.0, 1000.0])[np.clip(syllable, 0, 4)]
    clean = np.where(voiced, 0.3 * np.sin(2 * np.pi * freq * t), 0.0)
    return clean, clean + noise_rms * rng.standard_normal(t.size)


def test_stationary_noise_is_reduced():
    clean, noisy = _tone_in_noise(0.1)
    ss = SpectralSubtraction(SpectralSubtractionSettings())
    out = ss.denoise(noisy)
    assert out.shape == noisy.shape
    # waveform SNR (burst edges smear in 32 ms frames); 3 dB measured here, demand a clear 2 dB
    assert _snr_db(clean, out) > _snr_db(clean, noisy) + 2.0  # dB


def test_eq15_branches_exactly():
    s = SpectralSubtractionSettings(
        over_subtraction_a=2.0, gain_b=0.5, track_noise=False, leading_noise_ms=64
    )
    ss = SpectralSubtraction(s)
    _, noisy = _tone_in_noise(0.05, seed=1)
    sp = ss.spectra(noisy)
    p = np.abs(sp.noisy) ** 2
    e = p[: ss.n_leading].mean(axis=0)  # Eq 13 over fnT leading frames
    assert np.allclose(sp.noise_power, e)
    expected = np.where(p >= 2.0 * e, p - 2.0 * e, np.maximum(p - 0.5 * e, 0.0))
    assert np.allclose(sp.clean_power, expected)


def test_phase_is_kept():
    ss = SpectralSubtraction(SpectralSubtractionSettings(track_noise=False))
    _, noisy = _tone_in_noise(0.05, seed=2)
    sp = ss.spectra(noisy)
    out = ss.stft(ss.denoise(noisy).astype(np.float64))
    strong = sp.clean_power > 1e-3 * sp.clean_power.max()
    dphi = np.angle(out[strong] * np.conj(sp.noisy[strong]))
    assert np.median(np.abs(dphi)) < 0.05  # rad; overlap-add leaves a little


def test_noise_tracking_follows_a_servo_that_starts_later():
    rng = np.random.default_rng(3)
    n = 3 * RATE_HZ
    noise = 0.01 * rng.standard_normal(n)
    noise[RATE_HZ:] += 0.1 * np.sin(2 * np.pi * 400 * np.arange(n - RATE_HZ) / RATE_HZ)  # servo on at 1 s
    tracked = SpectralSubtraction(SpectralSubtractionSettings(track_noise=True)).denoise(noise)
    fixed = SpectralSubtraction(SpectralSubtractionSettings(track_noise=False)).denoise(noise)
    late = slice(2 * RATE_HZ, n)  # after the tracker had 1 s to follow
    assert np.sqrt(np.mean(tracked[late] ** 2)) < 0.3 * np.sqrt(np.mean(fixed[late] ** 2))


def test_paper_ranges_are_validated():
    with pytest.raises(ValidationError, match="over_subtraction_a"):
        SpectralSubtractionSettings(over_subtraction_a=0.5)
    with pytest.raises(ValidationError, match="gain_b"):
        SpectralSubtractionSettings(gain_b=0.0)
    with pytest.raises(ValidationError, match="hop_ms"):
        SpectralSubtractionSettings(frame_ms=16, hop_ms=32)
