"""The denoising front end chosen in config: raw, spectral, bp, fusion or enhancer.

Each front end is a callable (n,) float32 -> (n,) float32 at 16 kHz.  The
learned ones load their weights from ``speech/weights`` (written by
``rtctl train-denoiser``); missing weights are a clear error that names the
file and the command that makes it.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from speech.choices import FRONT_ENDS  # noqa: F401 - used here and re-exported; parsers import speech.choices
from speech.settings import SpeechSettings
from speech.spectral_subtraction import SpectralSubtraction

WEIGHT_FILES = {"bp": "bp.npz", "fusion": "fusion.npz", "enhancer": "enhancer.npz"}
DEFAULT_WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"

Denoiser = Callable[[np.ndarray], np.ndarray]


def weights_dir(settings: SpeechSettings) -> Path:
    return Path(settings.denoise.weights_dir) if settings.denoise.weights_dir else DEFAULT_WEIGHTS_DIR


def build_front_end(name: str, settings: SpeechSettings) -> Denoiser:
    """The denoiser called ``name``.

    Raises
    ------
    ValueError
        unknown name, or weights missing / not matching (names the file and ``rtctl train-denoiser``).
    """
    if name not in FRONT_ENDS:
        raise ValueError(f"unknown front end {name!r}; choose one of {', '.join(FRONT_ENDS)}")
    if name == "raw":
        return lambda x: np.asarray(x, dtype=np.float32)
    ss = SpectralSubtraction(settings.denoise.spectral, settings.audio.sample_rate_hz)
    if name == "spectral":
        return ss.denoise
    path = weights_dir(settings) / WEIGHT_FILES[name]
    if not path.exists():
        raise ValueError(f"front end {name!r} needs {path}; make it with `rtctl train-denoiser`")
    if name in ("bp", "fusion"):
        from speech.bp_network import BPDenoiser, BPNetwork

        return BPDenoiser(BPNetwork.load(path), ss, fusion=(name == "fusion")).denoise
    from speech.enhancer import Enhancer

    return Enhancer.load(path, ss).denoise
