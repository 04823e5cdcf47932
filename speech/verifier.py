"""The second, independent opinion: a small torch CNN that verifies each word pocketsphinx heard.

pocketsphinx's own scores separate right from wrong hypotheses poorly in
robot noise (measured on tuning clips: AUC 0.44-0.64 for the grammar vs
phone-loop ratio, acoustic score, posterior; see speech/NOTES.md), so a
command is accepted only when this classifier agrees on every word.

For each word segment of the hypothesis (pocketsphinx frames, 10 ms), the
log-mel spectrogram (40 bands, 25 ms window, 10 ms hop) from 3 frames
before to 3 after the segment is resampled to 40 frames and its mean
removed; the CNN maps this 40 x 40 patch (and the segment's log duration)
to a distribution over the vocabulary words plus ``<garbage>``.  The confidence
of a hypothesis is the smallest posterior of its own words.

Trained by ``rtctl train-denoiser`` on the tuning voices: word segments from
forced alignment of the clean speech (with +-2 frames of jitter), cut from
the noisy mixture, labelled with the spoken word; segments the grammar
decoder hypothesised in out-of-grammar speech and noise, labelled
``<garbage>``; and segments of wrong hypotheses labelled with the word really
spoken there (so disagreement exposes the error).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.signal

from speech.enhancer import band_matrix

GARBAGE = "<garbage>"
N_MELS = 40
PATCH_FRAMES = 40
MARGIN_FRAMES = 3
WIN, HOP, N_FFT = 400, 160, 512  # 25 ms / 10 ms at 16 kHz: the recognizer's frames


def log_mel(x: np.ndarray, rate_hz: int = 16000) -> np.ndarray:
    """(n,) audio -> (n_frames, N_MELS) log-mel, frame i centred near pocketsphinx frame i."""
    _, _, z = scipy.signal.stft(
        np.asarray(x, np.float64),
        fs=rate_hz,
        window="hann",
        nperseg=WIN,
        noverlap=WIN - HOP,
        nfft=N_FFT,
        boundary=None,
        padded=True,
    )
    power = np.abs(z.T) ** 2
    return np.log(power @ band_matrix(N_FFT // 2 + 1, rate_hz, N_MELS) + 1e-10).astype(np.float32)


def patch(mel: np.ndarray, start: int, end: int) -> np.ndarray:
    """(PATCH_FRAMES, N_MELS) patch of frames start-3 .. end+3, resampled in time, its mean removed.

    Removing the patch's own mean (one number) makes it level-invariant: an utterance-wide mean
    depended on how much noise or silence surrounded the word, and clean words were misjudged.
    """
    a = max(0, start - MARGIN_FRAMES)
    b = min(mel.shape[0] - 1, end + MARGIN_FRAMES)
    if b <= a:
        b = min(mel.shape[0] - 1, a + 1)
    src = np.linspace(a, b, PATCH_FRAMES)
    lo = np.floor(src).astype(int)
    hi = np.minimum(lo + 1, mel.shape[0] - 1)
    w = (src - lo)[:, None]
    out = (1 - w) * mel[lo] + w * mel[hi]
    return (out - out.mean()).astype(np.float32)


def build_network(n_classes: int):
    """The CNN (torch): 3 conv blocks, global average pool, linear layer with the log duration."""
    import torch

    class WordVerifier(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Sequential(
                torch.nn.Conv2d(1, 16, 3, padding=1),
                torch.nn.ReLU(),
                torch.nn.MaxPool2d(2),
                torch.nn.Conv2d(16, 32, 3, padding=1),
                torch.nn.ReLU(),
                torch.nn.MaxPool2d(2),
                torch.nn.Conv2d(32, 48, 3, padding=1),
                torch.nn.ReLU(),
                torch.nn.AdaptiveAvgPool2d(1),
            )
            self.head = torch.nn.Linear(48 + 1, n_classes)

        def forward(self, x, log_dur):
            h = self.conv(x.unsqueeze(1)).flatten(1)
            return self.head(torch.cat([h, log_dur.unsqueeze(1)], dim=1))

    return WordVerifier()


class Verifier:
    """Loaded classifier: ``word_posteriors(samples, segments)`` -> posterior of each segment's word."""

    def __init__(self, network, classes: list[str]):
        self.network = network.eval()
        self.classes = classes
        self.index = {w: i for i, w in enumerate(classes)}

    @classmethod
    def load(cls, path: str | Path) -> "Verifier":
        import torch

        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            classes = list(state.pop("__classes__"))  # type: ignore[arg-type]
            net = build_network(len(classes))
            net.load_state_dict(state)
        except Exception as exc:  # torch raises assorted types (UnpicklingError, RuntimeError, ...)
            raise ValueError(f"cannot load word verifier {path}: {exc}") from None
        return cls(net, classes)

    def save(self, path: str | Path) -> None:
        import torch

        state = dict(self.network.state_dict())
        state["__classes__"] = self.classes  # type: ignore[assignment]
        torch.save(state, path)

    def posteriors(self, samples: np.ndarray, segments: list[tuple[str, int, int]]) -> np.ndarray:
        """(n_segments, n_classes) posteriors for (word, start_frame, end_frame) segments."""
        import torch

        if not segments:
            return np.zeros((0, len(self.classes)), np.float32)
        mel = log_mel(samples)
        x = torch.from_numpy(np.stack([patch(mel, s, e) for _, s, e in segments]))
        dur = torch.tensor([np.log(max(1, e - s + 1)) for _, s, e in segments], dtype=torch.float32)
        with torch.no_grad():
            return torch.softmax(self.network(x, dur), dim=1).numpy()

    def agreement(self, samples: np.ndarray, segments: list[tuple[str, int, int]]) -> float:
        """Smallest posterior the classifier gives the hypothesised words (0 for unknown words)."""
        if not segments:
            return 0.0
        p = self.posteriors(samples, segments)
        return float(
            min(p[k, self.index[w]] if w in self.index else 0.0 for k, (w, _, _) in enumerate(segments))
        )
