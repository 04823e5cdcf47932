"""Coordinate reader: reads "alpha bravo three" from the speech embedding itself (CTC over 80 ms steps).

pocketsphinx's grammar decode finds real coordinates as recorded but collapses in room noise (right for
about 3 in 10 at 10 dB SNR on the validation speakers); the speech embedding (``speech.embedding``),
trained by Google on a large amount of real speech, keeps far more of a word in noise.  The reader is a
small recurrent network over the embedding sequence with one output per coordinate word plus the CTC
blank.  It is never asked for a free transcript: every coordinate of the template (columns x rows x
depths, 1,521 for 13 x 13 x 9) is scored by its CTC likelihood, and those are normalised into a posterior
over the grammar.  So its answer is always a valid coordinate, with the probability that it is that one
rather than another, given that the utterance is a coordinate at all (the utterance classifier decides
that).

The engine (``speech.embedding.EmbeddingRecognizer``) accepts the reader's coordinate when pocketsphinx
heard the same one and the reader gives it ``min_confidence_reader_agreed``, or alone at
``min_confidence_reader``; two acoustic models trained on different speech agreeing is the check that the
word verifier was before.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtctl.protocol.language import CommandKind, CommandLanguage

EMBED_DIM = 96
BLANK = 0  # CTC blank; word k of the reader's classes is output k + 1


def build_reader(n_words: int, width: int = 128, hidden: int = 96):
    """(batch, steps, 96) embeddings -> (batch, steps, n_words + 1) CTC log-probabilities (blank first)."""
    import torch

    class CoordinateReaderNet(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("mean", torch.zeros(EMBED_DIM))
            self.register_buffer("std", torch.ones(EMBED_DIM))
            self.inp = torch.nn.Sequential(
                torch.nn.Dropout(0.1),
                torch.nn.Linear(EMBED_DIM, width),
                torch.nn.ReLU(),
                torch.nn.Dropout(0.2),
            )
            self.rnn = torch.nn.GRU(
                width, hidden, num_layers=2, batch_first=True, bidirectional=True, dropout=0.2
            )
            self.out = torch.nn.Linear(2 * hidden, n_words + 1)

        def forward(self, x):
            h, _ = self.rnn(self.inp((x - self.mean) / self.std))
            return torch.log_softmax(self.out(h), dim=-1)

    return CoordinateReaderNet()


def save_reader(path, nets, words: list[str], hyper: dict, report: dict) -> None:
    """One or more reader networks (their posteriors are averaged) with their word classes."""
    import torch

    torch.save(
        {
            "kind": "coordinate_reader",
            "words": list(words),
            "hyper": dict(hyper),
            "report": report,
            "members": [n.state_dict() for n in nets],
        },
        Path(path),
    )


@dataclass(frozen=True)
class Reading:
    """The reader's best coordinate (canonical, "AB3"), its grammar posterior, and the runner-up's."""

    canonical: str
    posterior: float
    second: float

    def posterior_of(self, canonical: str | None) -> float:
        return self.posterior if canonical == self.canonical else 0.0


class CoordinateReader:
    """Loads a reader file and reads the coordinates of one language from embedding sequences.

    ValueError when the file is not a reader, or the language speaks a coordinate word the reader has no
    class for (another alphabet, more depths than it learnt).
    """

    def __init__(self, path, language: CommandLanguage):
        import torch

        path = Path(path)
        if not path.is_file():
            raise ValueError(f"{path}: no such coordinate reader file")
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # a truncated or foreign file: say which, not torch's traceback
            kind = exc.__class__.__name__
            raise ValueError(f"{path}: not a readable coordinate reader file ({kind})") from exc
        if not isinstance(blob, dict) or blob.get("kind") != "coordinate_reader":
            raise ValueError(f"{path}: not a coordinate reader file")
        self.words: list[str] = list(blob["words"])
        hyper = blob.get("hyper", {})
        self.nets = []
        for state in blob["members"]:
            net = build_reader(len(self.words), width=hyper.get("width", 128), hidden=hyper.get("hidden", 96))
            net.load_state_dict(state)
            net.eval()
            self.nets.append(net)
        if not self.nets:
            raise ValueError(f"{path}: no reader network in it")
        index = {w: k + 1 for k, w in enumerate(self.words)}
        targets = [c for c in language.all_commands() if c.kind is CommandKind.TARGET]
        labels = []
        for c in targets:
            spoken = language.spoken(c).split()
            missing = [w for w in spoken if w not in index]
            if missing:
                raise ValueError(f"{path}: the reader has no class for {', '.join(sorted(set(missing)))}")
            labels.append([index[w] for w in spoken])
        if len({len(lab) for lab in labels}) != 1:
            raise ValueError("coordinates of unequal word counts")  # a spoken coordinate is three words
        self.canonicals = [c.canonical for c in targets]
        self._labels = torch.tensor(labels, dtype=torch.long)

    def posteriors(self, embeddings: np.ndarray) -> np.ndarray:
        """(len(canonicals),) grammar posterior of (steps, 96) embeddings, the members' averaged; all 0
        when the input is too short for three words."""
        import torch

        x = torch.from_numpy(np.asarray(embeddings, np.float32))[None]
        steps = x.shape[1]
        n, words_per = self._labels.shape
        if steps < 2 * words_per:  # CTC cannot place three words and their separating blanks
            return np.zeros(n)
        ctc = torch.nn.CTCLoss(blank=BLANK, reduction="none", zero_infinity=False)
        total = torch.zeros(n, dtype=torch.float64)
        with torch.no_grad():
            for net in self.nets:
                lp = net(x).transpose(0, 1)  # (steps, 1, classes)
                nll = ctc(
                    lp.expand(steps, n, lp.shape[2]),
                    self._labels,
                    torch.full((n,), steps, dtype=torch.long),
                    torch.full((n,), words_per, dtype=torch.long),
                )
                total += torch.softmax(-nll.double(), dim=0)
        return (total / len(self.nets)).numpy()

    def read(self, embeddings: np.ndarray) -> Reading:
        """The best coordinate of (steps, 96) embeddings and its grammar posterior."""
        post = self.posteriors(embeddings)
        order = np.argsort(post)[::-1]
        return Reading(self.canonicals[int(order[0])], float(post[order[0]]), float(post[order[1]]))
