"""Utterance confidence from decoder measurements: a logistic model fitted on tuning data.

Features of one utterance (all from the two pocketsphinx passes of
:class:`speech.recognizer.GrammarRecognizer`):

- ``llr``: grammar path score minus free phone-loop score, per frame
  (x1000; the phone loop is the garbage model: close to 0 for in-grammar speech);
- ``ascore``: mean acoustic log score per frame over the words;
- ``worst_word``: the worst word's acoustic log score per frame (one wrong
  word in "alpha bravo three" shows here, not in the mean);
- ``log_posterior``: log of the bestpath posterior of the hypothesis;
- ``speech_fraction``: frames inside words / all frames;
- ``short``: 1 for one-word hypotheses (control words are easy for noise to fake).

The model is logistic regression (fitted with torch by
``rtctl train-denoiser``, saved as JSON).  Label 1 = the hypothesis parses
to exactly the spoken command; 0 = anything else (wrong command,
out-of-grammar speech, noise).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

FEATURES = ("llr", "ascore", "worst_word", "log_posterior", "speech_fraction", "short")
FILLERS = {"<s>", "</s>", "<sil>", "[NOISE]", "[SPEECH]", "NULL"}


def decoder_features(segs: list, grammar_log_score: float, phone_log_score: float, n_frames: int,
                     posterior: float) -> dict[str, float]:
    """Features of one decoded utterance; ``segs`` are (word, start, end, ascore, prob) tuples."""
    words = [s for s in segs if s[0] not in FILLERS]
    frames = [max(1, s[2] - s[1] + 1) for s in words]
    logs = [math.log(max(s[3], 1e-300)) for s in words]
    n_word_frames = max(1, sum(frames))
    return {
        "llr": 1000.0 * (grammar_log_score - phone_log_score) / max(1, n_frames),
        "ascore": sum(logs) / n_word_frames,
        "worst_word": min((lg / f for lg, f in zip(logs, frames)), default=-10.0),
        "log_posterior": math.log(max(posterior, 1e-30)),
        "speech_fraction": n_word_frames / max(1, n_frames),
        "short": 1.0 if len(words) == 1 else 0.0,
    }


@dataclass(frozen=True)
class ConfidenceModel:
    """Logistic regression on standardised features."""

    mean: tuple[float, ...]
    std: tuple[float, ...]
    weights: tuple[float, ...]
    bias: float

    @classmethod
    def default(cls) -> "ConfidenceModel":
        """The shipped model (speech/weights/confidence.json), or an llr-only fallback if absent."""
        path = Path(__file__).resolve().parent / "weights" / "confidence.json"
        if path.exists():
            return cls.load(path)
        # fallback before training: confidence rises with the grammar/phone-loop ratio only
        n = len(FEATURES)
        return cls((0.0,) * n, (1.0,) * n, (1.0,) + (0.0,) * (n - 1), 1.0)

    @classmethod
    def load(cls, path: str | Path) -> "ConfidenceModel":
        try:
            data = json.loads(Path(path).read_text())
            if tuple(data["features"]) != FEATURES:
                raise ValueError(f"features {data['features']} != {list(FEATURES)}")
            model = cls(tuple(map(float, data["mean"])), tuple(map(float, data["std"])),
                        tuple(map(float, data["weights"])), float(data["bias"]))
        except (OSError, KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"cannot load confidence model {path}: {exc}") from None
        if not len(model.mean) == len(model.std) == len(model.weights) == len(FEATURES):
            raise ValueError(f"confidence model {path}: expected {len(FEATURES)} values per vector")
        return model

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps({"features": list(FEATURES), "mean": self.mean, "std": self.std,
                                          "weights": self.weights, "bias": self.bias}, indent=2) + "\n")

    def confidence(self, features: dict[str, float]) -> float:
        z = self.bias + sum(w * (features[f] - m) / s
                            for f, m, s, w in zip(FEATURES, self.mean, self.std, self.weights))
        return 1.0 / (1.0 + math.exp(-max(-50.0, min(50.0, z))))


def fit_confidence(clips, language, settings, seed: int) -> tuple[ConfidenceModel, dict]:
    """Decode ``clips`` (raw front end) and fit the logistic model; returns (model, stats)."""
    import numpy as np
    import torch

    from speech.recognizer import GrammarRecognizer

    rec = GrammarRecognizer(language, settings.recognizer, settings.audio.sample_rate_hz)
    rows, labels = [], []
    for c in clips:
        r = rec.recognize(c.noisy)
        if not r.features:
            continue
        rows.append([r.features[f] for f in FEATURES])
        ok = False
        if r.text:
            try:
                ok = c.command is not None and language.parse(r.text) == c.command
            except ValueError:
                ok = False
        labels.append(1.0 if ok else 0.0)
    x = np.asarray(rows, dtype=np.float64)
    y = np.asarray(labels, dtype=np.float64)
    mean, std = x.mean(axis=0), x.std(axis=0) + 1e-6
    xt = torch.tensor((x - mean) / std, dtype=torch.float32)
    yt = torch.tensor(y, dtype=torch.float32)
    torch.manual_seed(seed)
    lin = torch.nn.Linear(len(FEATURES), 1)
    opt = torch.optim.LBFGS(lin.parameters(), max_iter=200)

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(lin(xt).squeeze(1), yt)
        loss = loss + 1e-3 * (lin.weight**2).sum()  # small L2 so separable data stays finite
        loss.backward()
        return loss

    opt.step(closure)
    model = ConfidenceModel(tuple(mean.tolist()), tuple(std.tolist()),
                            tuple(lin.weight.detach().numpy().ravel().tolist()), float(lin.bias.detach()))
    pred = np.array([model.confidence(dict(zip(FEATURES, row))) for row in x])
    return model, {"utterances": int(y.size), "positives": int(y.sum()),
                   "train_accuracy": float(np.mean((pred >= 0.5) == (y == 1.0)))}
