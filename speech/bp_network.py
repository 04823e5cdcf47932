"""The paper's BP (back-propagation) network, and its fusion with spectral subtraction.

What it maps (the paper does not say; our choice): one time-frequency cell
at a time, the local SNRs (dB, clipped to -20..40, /20) of the 3 x 3 cells
around it (previous, current, next frame x bins k-1, k, k+1) and the bin's
normalised frequency -> a gain in [0, 1] for that cell.  10 inputs, 10
hidden neurons (tanh; the paper's H1..H10 with bias 1), one sigmoid output.

- BP alone: local SNRs of the noisy spectrum against the tracked noise
  estimate; the gain multiplies the noisy STFT.  Target: ideal ratio mask
  clip(|S| / |Y|, 0, 1).
- Fusion (the paper): spectral subtraction first, then the network, fed the
  local SNRs of the subtracted spectrum, removes the musical noise; the gain
  multiplies the subtracted STFT.  Target: clip(|S| / |Y_ss|, 0, 1).

Training (:mod:`speech.training.train`) uses the paper's parameters: gradient
descent with momentum 0.8, learning rate 0.002, up to 600 epochs, error goal
MSE 0.001.  (The paper names MATLAB's "trainglm" training function; with
momentum and learning rate given that is gradient descent with momentum,
``traingdm``, which is what torch.optim.SGD(momentum=...) is.)
Inference is a few numpy matrix products, no torch needed at run time.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from speech.spectral_subtraction import Spectra, SpectralSubtraction

N_INPUTS = 10


def local_snr_features(power: np.ndarray, noise_power: np.ndarray) -> np.ndarray:
    """(n_frames, n_bins) powers -> (n_frames * n_bins, 10) features (3 x 3 local SNRs + frequency)."""
    snr_db = 10.0 * np.log10((power + 1e-12) / (noise_power + 1e-12))
    z = np.clip(snr_db, -20.0, 40.0) / 20.0
    padded = np.pad(z, 1, mode="edge")
    n_f, n_b = z.shape
    cols = [padded[1 + di : 1 + di + n_f, 1 + dk : 1 + dk + n_b] for di in (-1, 0, 1) for dk in (-1, 0, 1)]
    freq = np.broadcast_to(np.linspace(0.0, 1.0, n_b), (n_f, n_b))
    return np.stack(cols + [freq], axis=-1).reshape(-1, N_INPUTS).astype(np.float32)


class BPNetwork:
    """Weights of the 10-10-1 network; ``gain(features)`` -> (m,) gains in [0, 1]."""

    def __init__(self, w1: np.ndarray, b1: np.ndarray, w2: np.ndarray, b2: np.ndarray):
        if w1.shape[0] != N_INPUTS or w2.shape != (w1.shape[1], 1):
            raise ValueError(
                f"BP weights have shapes {w1.shape}, {w2.shape}; expected ({N_INPUTS}, h), (h, 1)"
            )
        self.w1, self.b1, self.w2, self.b2 = (np.asarray(a, dtype=np.float32) for a in (w1, b1, w2, b2))

    @classmethod
    def load(cls, path: str | Path) -> "BPNetwork":
        try:
            with np.load(path) as f:
                return cls(f["w1"], f["b1"], f["w2"], f["b2"])
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"cannot load BP network weights from {path}: {exc}") from None

    def save(self, path: str | Path) -> None:
        np.savez(path, w1=self.w1, b1=self.b1, w2=self.w2, b2=self.b2)

    def gain(self, features: np.ndarray) -> np.ndarray:
        h = np.tanh(features @ self.w1 + self.b1)
        return (1.0 / (1.0 + np.exp(-(h @ self.w2 + self.b2)))).ravel()


class BPDenoiser:
    """BP network alone on the noisy spectrum (``fusion=False``) or after spectral subtraction (the paper)."""

    def __init__(self, network: BPNetwork, subtraction: SpectralSubtraction, fusion: bool):
        self.network = network
        self.subtraction = subtraction
        self.fusion = fusion

    def inputs(self, sp: Spectra) -> tuple[np.ndarray, np.ndarray]:
        """(features, the power the gain applies to) for one utterance's spectra."""
        power = sp.clean_power if self.fusion else np.abs(sp.noisy) ** 2
        return local_snr_features(power, sp.noise_power), power

    def denoise(self, x: np.ndarray) -> np.ndarray:
        sp = self.subtraction.spectra(x)
        feats, power = self.inputs(sp)
        g = self.network.gain(feats).reshape(power.shape)
        return self.subtraction.resynthesize(sp.noisy, power * g**2, len(x))
