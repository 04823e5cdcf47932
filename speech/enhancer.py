"""Our learned enhancer: a small frame-context mask network (numpy inference, torch training).

Why this shape: the paper's BP network sees one 3 x 3 cell neighbourhood, too
little to tell a servo harmonic from a voiced formant; this network sees a
whole 90 ms window (5 frames of 32 ms, hop 16 ms) of band SNRs against the tracked
noise estimate and predicts a gain for every bin of the centre frame, so it
can learn the harmonic combs, clicks and babble of the robot room.

Input per frame: local SNR (dB vs the tracked noise estimate of
:class:`SpectralSubtraction`, clipped -20..40, /20) pooled into
``N_BANDS`` bands of equal mel width, for frames i-2..i+2 (N_BANDS * 5
values).  Two hidden layers of 128 (ReLU), sigmoid output per bin (257).
The gain is floored (``GAIN_FLOOR``) because pocketsphinx tolerates residual
noise better than the holes a hard mask leaves.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from speech.spectral_subtraction import Spectra, SpectralSubtraction

N_BANDS = 40
CONTEXT = 2  # frames each side
GAIN_FLOOR = 0.1


def band_matrix(n_bins: int, rate_hz: int, n_bands: int = N_BANDS) -> np.ndarray:
    """(n_bins, n_bands) triangular mel-spaced pooling weights, each band's weights summing to 1."""
    mel = lambda f: 2595.0 * np.log10(1.0 + f / 700.0)  # noqa: E731
    freqs = np.linspace(0.0, rate_hz / 2, n_bins)
    edges = np.linspace(mel(0.0), mel(rate_hz / 2), n_bands + 2)
    m = mel(freqs)
    w = np.zeros((n_bins, n_bands))
    for b in range(n_bands):
        lo, c, hi = edges[b], edges[b + 1], edges[b + 2]
        w[:, b] = np.clip(np.minimum((m - lo) / (c - lo), (hi - m) / (hi - c)), 0.0, None)
        if w[:, b].sum() == 0:  # narrow low band: nearest bin
            w[np.argmin(np.abs(m - c)), b] = 1.0
    return (w / w.sum(axis=0, keepdims=True)).astype(np.float32)


def frame_features(sp: Spectra, bands: np.ndarray) -> np.ndarray:
    """(n_frames, n_bins) spectra -> (n_frames, N_BANDS * (2 * CONTEXT + 1)) features."""
    power = np.abs(sp.noisy) ** 2
    snr_db = 10.0 * np.log10(((power + 1e-12) @ bands) / ((sp.noise_power + 1e-12) @ bands))
    z = np.clip(snr_db, -20.0, 40.0) / 20.0
    padded = np.pad(z, ((CONTEXT, CONTEXT), (0, 0)), mode="edge")
    n = z.shape[0]
    return np.concatenate([padded[c : c + n] for c in range(2 * CONTEXT + 1)], axis=1).astype(np.float32)


class Enhancer:
    """The mask network; weights are a list of (W, b) layers, ReLU between, sigmoid at the end."""

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]], subtraction: SpectralSubtraction):
        self.layers = [(np.asarray(w, np.float32), np.asarray(b, np.float32)) for w, b in layers]
        self.subtraction = subtraction
        self.bands = band_matrix(subtraction.n_bins, subtraction.rate_hz)
        n_in = self.bands.shape[1] * (2 * CONTEXT + 1)
        if self.layers[0][0].shape[0] != n_in or self.layers[-1][0].shape[1] != subtraction.n_bins:
            raise ValueError(
                f"enhancer weights map {self.layers[0][0].shape[0]} -> {self.layers[-1][0].shape[1]}; this "
                f"front end needs {n_in} -> {subtraction.n_bins} (frame_ms changed since training?)"
            )

    @classmethod
    def load(cls, path: str | Path, subtraction: SpectralSubtraction) -> "Enhancer":
        try:
            with np.load(path) as f:
                n = len([k for k in f.files if k.startswith("w")])
                layers = [(f[f"w{i}"], f[f"b{i}"]) for i in range(n)]
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"cannot load enhancer weights from {path}: {exc}") from None
        return cls(layers, subtraction)

    def save(self, path: str | Path) -> None:
        arrays = {}
        for i, (w, b) in enumerate(self.layers):
            arrays[f"w{i}"], arrays[f"b{i}"] = w, b
        np.savez(path, **arrays)

    def gain(self, features: np.ndarray) -> np.ndarray:
        h = features
        for i, (w, b) in enumerate(self.layers):
            h = h @ w + b
            if i < len(self.layers) - 1:
                h = np.maximum(h, 0.0)
        return GAIN_FLOOR + (1.0 - GAIN_FLOOR) / (1.0 + np.exp(-h))

    def denoise(self, x: np.ndarray) -> np.ndarray:
        sp = self.subtraction.spectra(x)
        g = self.gain(frame_features(sp, self.bands))
        return self.subtraction.istft(sp.noisy * g, len(x))
