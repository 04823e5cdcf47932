"""Test audio for the speech node: tone bursts the endpointer cuts into pieces, between floor noise.

Tests import it as ``from tone_stream import tone_stream`` (pytest puts tests/speech on sys.path: the
folder has a conftest.py and no __init__.py)."""

from __future__ import annotations

import numpy as np

RATE_HZ = 16000


def tone_stream(*parts) -> np.ndarray:
    """("b", seconds) a 440 Hz burst at -10 dBFS, ("g", seconds) floor noise at -60 dBFS; (n,) float32."""
    rng = np.random.default_rng(7)
    out = []
    for kind, sec in parts:
        n = int(sec * RATE_HZ)
        x = 1e-3 * rng.standard_normal(n)
        if kind == "b":
            x = x + 0.3 * np.sin(2 * np.pi * 440.0 * np.arange(n) / RATE_HZ)
        out.append(x.astype(np.float32))
    return np.concatenate(out)
