"""The paper's spectral subtraction (section 2.3.3, Eq 13-16), plus noise tracking.

Per STFT frame i and frequency bin k of the preprocessed signal y:

- Eq 13: noise energy ``E(k) = 1/fnT * sum_{i<fnT} |y_i(k)|^2`` over the
  leading unvoiced frames (``leading_noise_ms``);
- Eq 14: phase ``y_i^a(k) = arctan(Im y_i(k) / Re y_i(k))``, kept;
- Eq 15: ``|y'_i(k)|^2 = |y_i(k)|^2 - a E(k)`` where ``|y_i(k)|^2 >= a E(k)``,
  else ``|y_i(k)|^2 - b E(k)``; over-subtraction ``a >= 1``, gain ``0 < b <= 1``.
  The second branch is negative where ``|y_i(k)|^2 < b E(k)``; a power cannot
  be, so it is floored at 0 there (the paper does not say);
- Eq 16: ``y'_i(k) = |y'_i(k)| exp(j y_i^a(k))``, then the inverse FFT
  (overlap-add, :func:`scipy.signal.istft`).

Our addition (``track_noise``): after the leading frames, E(k) keeps
following the noise by recursive averaging over frames judged non-speech
(frame power less than ``speech_snr_db`` above the current estimate).  A
servo that starts during the utterance looks like speech to that rule, so
E(k) is also held at least at the per-bin minimum of the smoothed power over
the last ``min_window_ms`` (minimum statistics, Martin 2001): speech does not
hold one bin that long, a servo does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.ndimage
import scipy.signal

from speech.settings import SpectralSubtractionSettings

MIN_STAT_ALPHA = 0.8  # periodogram smoothing before the minimum (per 16 ms hop)
MIN_STAT_BIAS = 1.5  # the minimum of a smoothed noise periodogram underestimates its mean


@dataclass(frozen=True)
class Spectra:
    """STFT of one utterance and what spectral subtraction made of it.

    Arrays are (n_frames, n_bins): ``noisy`` complex STFT, ``noise_power`` the
    noise estimate E used at each frame, ``clean_power`` |y'|^2 (Eq 15).
    """

    noisy: np.ndarray
    noise_power: np.ndarray
    clean_power: np.ndarray


class SpectralSubtraction:
    """Spectral subtraction for audio at ``rate_hz``; ``denoise`` maps (n,) -> (n,) float32."""

    def __init__(self, settings: SpectralSubtractionSettings, rate_hz: int = 16000):
        self.settings = settings
        self.rate_hz = rate_hz
        self.n_fft = int(round(settings.frame_ms * rate_hz / 1000.0))
        self.hop = int(round(settings.hop_ms * rate_hz / 1000.0))
        self.n_leading = max(1, int(round(settings.leading_noise_ms / settings.hop_ms)))  # fnT

    @property
    def n_bins(self) -> int:
        return self.n_fft // 2 + 1

    def stft(self, x: np.ndarray) -> np.ndarray:
        """(n,) -> (n_frames, n_bins) complex STFT (Hann window)."""
        _, _, z = scipy.signal.stft(
            x,
            fs=self.rate_hz,
            window="hann",
            nperseg=self.n_fft,
            noverlap=self.n_fft - self.hop,
            boundary="even",
            padded=True,
        )
        return z.T

    def istft(self, z: np.ndarray, n: int) -> np.ndarray:
        """(n_frames, n_bins) complex -> (n,) float32 (overlap-add)."""
        _, x = scipy.signal.istft(
            z.T,
            fs=self.rate_hz,
            window="hann",
            nperseg=self.n_fft,
            noverlap=self.n_fft - self.hop,
            boundary=True,
        )
        out = np.zeros(n, dtype=np.float32)
        m = min(n, x.size)
        out[:m] = x[:m]
        return out

    def spectra(self, x: np.ndarray) -> Spectra:
        """Eq 13 and 15 on every frame, with the noise estimate tracked through non-speech frames."""
        s = self.settings
        y = self.stft(np.asarray(x, dtype=np.float64))
        p = np.abs(y) ** 2  # amplitude quadratic |y_i(k)|^2
        n_lead = min(self.n_leading, p.shape[0])
        e = p[:n_lead].mean(axis=0) + 1e-12  # Eq 13
        noise = np.empty_like(p)
        speech_ratio = 10.0 ** (s.speech_snr_db / 10.0)
        window = int(round(s.min_window_ms / s.hop_ms))
        if s.track_noise and window > 0:
            # smoothed periodogram, then its running minimum over the past `window` frames
            smooth = scipy.signal.lfilter([1 - MIN_STAT_ALPHA], [1, -MIN_STAT_ALPHA], p, axis=0)
            run_min = scipy.ndimage.minimum_filter1d(smooth, size=window, axis=0, origin=(window - 1) // 2)
        for i in range(p.shape[0]):
            if s.track_noise and i >= n_lead:
                if p[i].sum() < speech_ratio * e.sum():
                    e = s.noise_update_alpha * e + (1.0 - s.noise_update_alpha) * p[i]
                if window > 0 and i >= window:
                    e = np.maximum(e, MIN_STAT_BIAS * run_min[i])
            noise[i] = e
        a, b = s.over_subtraction_a, s.gain_b
        clean = np.where(p >= a * noise, p - a * noise, p - b * noise)  # Eq 15
        return Spectra(noisy=y, noise_power=noise, clean_power=np.maximum(clean, 0.0))

    def resynthesize(self, noisy: np.ndarray, power: np.ndarray, n: int) -> np.ndarray:
        """Eq 14 + 16: magnitude sqrt(power) with the noisy phase, inverse FFT -> (n,) float32."""
        phase = np.arctan2(noisy.imag, noisy.real)  # Eq 14
        return self.istft(np.sqrt(power) * np.exp(1j * phase), n)

    def denoise(self, x: np.ndarray) -> np.ndarray:
        """Spectral subtraction of (n,) float32 audio; returns (n,) float32."""
        sp = self.spectra(x)
        return self.resynthesize(sp.noisy, sp.clean_power, len(x))
