"""Synthetic robot-room noise: servo whine that starts and stops, gear tones, fan, clicks, babble.

Used by the training command and the voice benchmark.  Everything is drawn
from a ``numpy.random.Generator`` so a seed reproduces the noise exactly.
Signals are (n,) float32 at ``rate_hz``, unit-free (scaled to an SNR by
:func:`mix_at_snr`).
"""

from __future__ import annotations

import numpy as np
import scipy.signal


def _envelope_on_off(
    n: int, rate_hz: int, rng: np.random.Generator, mean_on_s: float, mean_off_s: float, ramp_s: float = 0.08
) -> np.ndarray:
    """0/1 envelope with exponential on/off durations and smooth ramps (a servo starting and stopping)."""
    env = np.zeros(n)
    t, on = 0, bool(rng.random() < 0.6)
    while t < n:
        dur = int(rng.exponential(mean_on_s if on else mean_off_s) * rate_hz) + 1
        if on:
            env[t : t + dur] = 1.0
        t += dur
        on = not on
    k = max(1, int(ramp_s * rate_hz))
    return np.convolve(env, np.ones(k) / k, mode="same")


def servo_whine(n: int, rate_hz: int, rng: np.random.Generator) -> np.ndarray:
    """Harmonics of a motor frequency that ramps with speed; switches on and off."""
    f0 = rng.uniform(180.0, 900.0)
    # speed profile: slow wander of the commutation frequency (+-30 %)
    wander = scipy.signal.sosfiltfilt(
        scipy.signal.butter(2, 2.0, fs=rate_hz, output="sos"), rng.standard_normal(n)
    )
    wander = wander / (np.abs(wander).max() + 1e-9)
    phase = 2 * np.pi * np.cumsum(f0 * (1 + 0.3 * wander)) / rate_hz
    x = sum(rng.uniform(0.2, 1.0) / k * np.sin(k * phase + rng.uniform(0, 2 * np.pi)) for k in range(1, 7))
    return x * _envelope_on_off(n, rate_hz, rng, 0.8, 0.6)


def gear_tone(n: int, rate_hz: int, rng: np.random.Generator) -> np.ndarray:
    """Gear-mesh tone, amplitude-modulated at the shaft rate, with sidebands."""
    t = np.arange(n) / rate_hz
    fm, fs = rng.uniform(1000.0, 3000.0), rng.uniform(5.0, 30.0)
    return (
        (1 + 0.6 * np.sin(2 * np.pi * fs * t))
        * np.sin(2 * np.pi * fm * t)
        * _envelope_on_off(n, rate_hz, rng, 1.0, 0.8)
    )


def fan(n: int, rate_hz: int, rng: np.random.Generator) -> np.ndarray:
    """Stationary low-passed broadband noise plus a blade-pass tone (cabinet fan)."""
    t = np.arange(n) / rate_hz
    sos = scipy.signal.butter(2, rng.uniform(400.0, 1500.0), fs=rate_hz, output="sos")
    x = scipy.signal.sosfilt(sos, rng.standard_normal(n))
    x /= x.std() + 1e-9
    return x + 0.3 * np.sin(2 * np.pi * rng.uniform(80.0, 240.0) * t)


def clicks(n: int, rate_hz: int, rng: np.random.Generator) -> np.ndarray:
    """Relay / gear-backlash clicks: short decaying bursts at random times (about 2 per second)."""
    x = np.zeros(n)
    k = int(rng.poisson(2.0 * n / rate_hz))
    length = int(0.01 * rate_hz)
    decay = np.exp(-np.arange(length) / (0.002 * rate_hz))
    for start in rng.integers(0, max(1, n - length), size=k):
        x[start : start + length] += rng.uniform(1.0, 4.0) * rng.standard_normal(length) * decay
    return x


def babble(n: int, rate_hz: int, rng: np.random.Generator, speech_bank: list[np.ndarray]) -> np.ndarray:
    """3-5 overlapping talkers drawn from ``speech_bank`` (other people in the room)."""
    if not speech_bank:
        return np.zeros(n)
    x = np.zeros(n)
    for _ in range(int(rng.integers(3, 6))):
        pos = int(rng.integers(-n // 2, n))
        while pos < n:  # keep each talker going over the whole clip
            s = speech_bank[int(rng.integers(len(speech_bank)))]
            a, b = max(pos, 0), min(pos + s.size, n)
            if b > a:
                x[a:b] += s[a - pos : b - pos] / (s.std() + 1e-9)
            pos += s.size + int(rng.uniform(0.05, 0.4) * rate_hz)
    return x


def robot_noise(
    n: int,
    rate_hz: int,
    rng: np.random.Generator,
    speech_bank: list[np.ndarray] | None = None,
) -> np.ndarray:
    """A random mixture of the robot-room noise sources, (n,) float32 with unit RMS."""
    sources = [
        (rng.uniform(0.5, 1.5), servo_whine(n, rate_hz, rng)),
        (rng.uniform(0.0, 0.6), gear_tone(n, rate_hz, rng)),
        (rng.uniform(0.2, 0.8), fan(n, rate_hz, rng)),
        (rng.uniform(0.0, 0.5), clicks(n, rate_hz, rng)),
    ]
    if speech_bank:
        sources.append((rng.uniform(0.0, 0.6), babble(n, rate_hz, rng, speech_bank)))
    x = np.zeros(n)
    for weight, src in sources:  # weight = RMS of each source relative to the others
        rms = np.sqrt(np.mean(src**2))
        if rms > 0:
            x += weight * src / rms
    return (x / (np.sqrt(np.mean(x**2)) + 1e-12)).astype(np.float32)


def active_rms(speech: np.ndarray, rate_hz: int, frame_s: float = 0.02, below_peak_db: float = 30.0) -> float:
    """RMS of the frames of ``speech`` within ``below_peak_db`` of its loudest frame (active speech level)."""
    k = max(1, int(frame_s * rate_hz))
    m = speech.size // k
    if m == 0:
        return float(np.sqrt(np.mean(speech**2)))
    e = np.mean(speech[: m * k].reshape(m, k) ** 2, axis=1)
    keep = e >= e.max() * 10 ** (-below_peak_db / 10)
    return float(np.sqrt(np.mean(e[keep])))


def mix_at_snr(speech: np.ndarray, noise: np.ndarray, snr_db: float, rate_hz: int) -> np.ndarray:
    """``speech + g * noise[:len(speech)]`` with g chosen so active speech level / noise RMS = ``snr_db``.

    Callers pad ``speech`` with zeros first to place it (leading noise for Eq 13).
    """
    if noise.size < speech.size:
        raise ValueError(f"noise ({noise.size} samples) shorter than speech ({speech.size})")
    noise = noise[: speech.size]
    g = active_rms(speech, rate_hz) / (np.sqrt(np.mean(noise**2)) + 1e-12) / 10 ** (snr_db / 20)
    return (speech + g * noise).astype(np.float32)
