"""In-domain neural command recognizer: log-mel -> conv + bidirectional GRU -> CTC over the command words.

Why: pocketsphinx's en-us model decodes espeak-ng voices in robot noise (servo,
babble) badly (52 % exact at 20 dB on held-out voices, speech/NOTES.md); a
small network trained on exactly this vocabulary, these voices and this noise
does far better and decodes in a few milliseconds.

Network (``build_network``): 40 log-mel bands (25 ms window, 10 ms hop),
per-band mean removed over the utterance -> Conv1d 5 (stride 3, 30 ms
frames) -> Conv1d 3 -> 2-layer bidirectional GRU -> linear layer to the
classes ``<blank>``, every vocabulary word of :class:`CommandLanguage`, and
``<garbage>`` (any other word, trained on out-of-grammar speech).

Decoding is constrained by the grammar: every spoken phrase of the language
(all targets and every control phrase, enumerated from the language) is
scored by its CTC log-likelihood in one pass over a trie of the phrases (speech/ctc_trie.py; one
batched ``ctc_loss`` call gives the same scores to 1e-9 nats, 8x slower).  The
alternatives that are *not* commands are the free word-loop best path (greedy
CTC decoding: garbage, partial commands such as "india alpha") and the
blank-only path (noise).  The confidence of a command is its posterior
among all those alternatives (phrases with the same meaning, "go" and
"confirm", add up; so do free-loop paths that parse to it, e.g. "... stop").
An ensemble (``[speech.recognizer.neural] ensemble_weights``; which networks ship and how
each was trained: speech/NOTES.md, "The neural recognizer") scores every
alternative with each network (on ``decode_threads`` threads) and averages the log-likelihoods
(``frame_phases`` also scores shifted framings, measured and off).
A command with a confusable twin that keeps too much posterior (a "five" whose "nine"
is close: ``confusable_twins``) is rejected rather than accepted.  ``partial_alternatives``
(off, measured) also scores every target prefix and lone non-command word ("show", "alpha
bravo") as no command.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rtctl.protocol.language import CONTROL_WORDS, Command, CommandError, CommandKind, CommandLanguage
from speech.ctc_trie import FLOOR_NATS, PhraseTrie
from speech.enhancer import band_matrix

BLANK = "<blank>"
GARBAGE = "<garbage>"
N_MELS = 40
WIN, HOP, N_FFT = 400, 160, 512  # 25 ms / 10 ms at 16 kHz
SUBSAMPLE = 3  # network frames are 30 ms (measured: a 2-layer GRU at 20 ms frames trained 1.5x slower)
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "recognizer.pt"


def features(x, rate_hz: int = 16000):
    """(batch, n) or (n,) float audio (numpy or torch) -> (batch, frames, N_MELS) normalised log-mel
    (torch)."""
    import torch

    x = torch.as_tensor(np.asarray(x, np.float32) if not isinstance(x, torch.Tensor) else x)
    if x.dim() == 1:
        x = x.unsqueeze(0)
    spec = torch.stft(
        x, N_FFT, HOP, WIN, window=_window(), center=True, return_complex=True
    )  # (batch, bins, frames)
    power = spec.real**2 + spec.imag**2
    mel = torch.log(torch.einsum("bft,fm->btm", power, _mel(rate_hz)) + 1e-9)
    return (mel - mel.mean(dim=1, keepdim=True)) / 4.0


_CACHE: dict = {}


def _window():
    import torch

    if "window" not in _CACHE:
        _CACHE["window"] = torch.hann_window(WIN)
    return _CACHE["window"]


def _mel(rate_hz: int):
    import torch

    key = ("mel", rate_hz)
    if key not in _CACHE:
        _CACHE[key] = torch.from_numpy(band_matrix(N_FFT // 2 + 1, rate_hz, N_MELS))
    return _CACHE[key]


def build_network(n_classes: int, hidden: int = 64, channels: int = 128):
    """The acoustic model (torch): log-mel frames -> per-30-ms-frame class log-probabilities."""
    import torch

    class CommandNet(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Sequential(
                torch.nn.Conv1d(N_MELS, channels, 5, stride=SUBSAMPLE, padding=2),
                torch.nn.ReLU(),
                torch.nn.Conv1d(channels, channels, 3, padding=1),
                torch.nn.ReLU(),
            )
            self.gru = torch.nn.GRU(
                channels, hidden, num_layers=2, batch_first=True, bidirectional=True, dropout=0.1
            )
            self.out = torch.nn.Linear(2 * hidden, n_classes)

        def forward(self, mel):  # (batch, frames, N_MELS) -> (batch, frames / 3, n_classes) log-probs
            h = self.conv(mel.transpose(1, 2)).transpose(1, 2)
            h, _ = self.gru(h)
            return torch.log_softmax(self.out(h), dim=-1)

    return CommandNet()


def classes_for(language: CommandLanguage) -> list[str]:
    """Output classes: blank, the language's vocabulary (sorted), garbage."""
    return [BLANK] + sorted(language.vocabulary()) + [GARBAGE]


def phrases(language: CommandLanguage) -> list[tuple[str, Command]]:
    """Every spoken phrase of the language with its command (targets, then each control phrase)."""
    out = [(language.spoken(c), c) for c in language.all_commands() if c.kind is CommandKind.TARGET]
    out += [(p, language.parse(p)) for p in sorted(CONTROL_WORDS)]
    return out


def partial_phrases(language: CommandLanguage) -> list[str]:
    """Word sequences that are *not* commands but sound like a part of one: every proper prefix of a
    target ("alpha", "alpha bravo") and every vocabulary word that is no command on its own ("show",
    "three").  Scored as explicit non-command alternatives (``NeuralDecoder(partials=True)``): without
    them a lone "show" competes only with the commands, the greedy path and noise, and the command
    that sounds most like it ("stop") can take its probability."""
    commands = {p for p, _ in phrases(language)}
    out: dict[str, None] = {}
    for p, c in phrases(language):
        if c.kind is CommandKind.TARGET:
            words = p.split()
            for k in range(1, len(words)):
                out.setdefault(" ".join(words[:k]))
    for w in sorted(language.vocabulary()):
        out.setdefault(w)
    return [p for p in out if p not in commands and _is_no_command(language, p)]


def _is_no_command(language: CommandLanguage, text: str) -> bool:
    try:
        language.parse(text)
    except CommandError:
        return True
    return False


def _load_network(path):
    state, classes, hyper = load_state(path)
    net = build_network(len(classes), **hyper)
    try:
        net.load_state_dict(state)
    except RuntimeError as exc:
        raise ValueError(f"cannot load neural recognizer {path}: {exc}") from None
    return net, classes


def load_state(path: str | Path) -> tuple[dict, list[str], dict]:
    """(state_dict, classes, hyper-parameters) from a saved recognizer; ValueError names the file."""
    import torch

    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        classes = list(state.pop("__classes__"))  # type: ignore[arg-type]
        hyper = dict(state.pop("__hyper__"))  # type: ignore[arg-type]
    except FileNotFoundError:
        raise ValueError(f"neural recognizer weights {path} missing; make them with "
                         "`rtctl train-denoiser --only recognizer`") from None
    except Exception as exc:  # torch raises assorted types (UnpicklingError, RuntimeError, KeyError ...)
        raise ValueError(f"cannot load neural recognizer {path}: {exc}") from None
    return state, classes, hyper


def save_state(path: str | Path, network, classes: list[str], hyper: dict) -> None:
    import torch

    state = {k: v.clone() for k, v in network.state_dict().items()}
    state["__classes__"] = list(classes)  # type: ignore[assignment]
    state["__hyper__"] = dict(hyper)  # type: ignore[assignment]
    torch.save(state, path)


@dataclass(frozen=True)
class Scores:
    """Grammar-constrained decoding of one utterance."""

    command: Command | None  # best alternative if it is a command
    text: str  # words of the best alternative (free-loop text when that wins)
    confidence: float  # posterior of ``command`` (0 when the best alternative is not a command)
    free_text: str  # greedy (free word loop) decoding
    segments: tuple[tuple[str, int, int], ...]  # greedy words with first / last 10 ms frame
    n_frames: int  # 10 ms frames
    # the smallest, over the ensemble's networks (and frame phases), of that network's own posterior
    # of ``command`` (1.0 for one network or no command): low when the networks disagree
    member_agreement: float = 1.0
    # the fused posterior of every command with any (canonical form -> posterior; empty when no
    # command wins): what the recognizer's confusable-twin rule compares
    posteriors: Mapping[str, float] = field(default_factory=dict)


class NeuralDecoder:
    """Trained network + the grammar's phrases; ``score(samples)`` -> :class:`Scores`."""

    def __init__(
        self,
        network,
        classes: list[str],
        language: CommandLanguage,
        rate_hz: int = 16000,
        partials: bool = False,
        extra_networks: tuple = (),
        frame_phases: int = 1,
        decode_threads: int = 1,
    ):
        if not 1 <= int(frame_phases) <= SUBSAMPLE:
            raise ValueError(f"frame_phases must be 1..{SUBSAMPLE}, got {frame_phases}")
        if not 1 <= int(decode_threads) <= 8:
            raise ValueError(f"decode_threads must be 1..8, got {decode_threads}")
        self.frame_phases = int(frame_phases)
        # the ensemble's networks run on this many threads (torch releases the GIL inside its
        # kernels, so two threads use both cores); the scores are the same as one after another
        self.decode_threads = int(decode_threads)
        self._pool = None
        self.network = network.eval()
        # an ensemble: every network scores every alternative, the scores are fused (see score)
        self.networks = [self.network] + [n.eval() for n in extra_networks]
        self.classes = classes
        self.language = language
        self.rate_hz = rate_hz
        index = {w: i for i, w in enumerate(classes)}
        missing = sorted(set(language.vocabulary()) - set(index))
        if missing:
            raise ValueError(
                f"neural recognizer was trained without the words {missing}; retrain it for this language "
                "(`rtctl train-denoiser --only recognizer`)"
            )
        self.index = index
        self.phrases = phrases(language)
        self._phrase_keys = np.array([c.canonical for _, c in self.phrases])  # each phrase's command
        # non-command alternatives scored beside the commands (their posterior counts as "no command")
        self.partials = partial_phrases(language) if partials else []
        seqs = [[index[w] for w in p.split()] for p in [p for p, _ in self.phrases] + self.partials]
        self._trie = PhraseTrie(seqs, blank=0)  # every phrase and partial, scored in one pass per network

    @classmethod
    def load(
        cls,
        path: str | Path,
        language: CommandLanguage,
        rate_hz: int = 16000,
        partials: bool = False,
        extra_paths: tuple = (),
        frame_phases: int = 1,
        decode_threads: int = 1,
    ) -> "NeuralDecoder":
        """The recognizer in ``path`` (and the ensemble members in ``extra_paths``, which must have the
        same classes); ValueError names a missing, corrupt or mismatched file."""
        net, classes = _load_network(path)
        extra = []
        for other in extra_paths:
            member, member_classes = _load_network(other)
            if member_classes != classes:
                raise ValueError(f"ensemble member {other} has other classes than {path}; retrain it")
            extra.append(member)
        return cls(net, classes, language, rate_hz, partials, tuple(extra), frame_phases, decode_threads)

    def member_log_probs(self, samples: np.ndarray) -> list:
        """(frames, n_classes) log-probabilities of one utterance (torch, no grad) from every network
        of the ensemble, the primary one first, each at every frame phase (shift 0 first)."""
        import torch

        with torch.no_grad():
            mel = features(samples, self.rate_hz)  # (1, frames, N_MELS)
            if self.frame_phases == 1 or mel.shape[1] < 2 * self.frame_phases:  # too short to shift
                return [lp[0] for lp in self._run_networks(mel)]
            # the shifted framings as one batch, cut to a common length (the last <= 20 ms of the
            # unshifted one go): 3 phases cost 1.3 single passes instead of 3 (measured, one thread)
            n = mel.shape[1] - (self.frame_phases - 1)
            batch = torch.cat([mel[:, shift : shift + n] for shift in range(self.frame_phases)], dim=0)
            return [lp for out in self._run_networks(batch) for lp in out]

    def _run_networks(self, mel) -> list:
        """Every network on ``mel``, in ensemble order: one after another, or on ``decode_threads``."""
        import torch

        if self.decode_threads == 1 or len(self.networks) == 1:
            return [net(mel) for net in self.networks]
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(self.decode_threads, thread_name_prefix="ensemble")

        def run(net):
            with torch.no_grad():  # grad mode is per thread
                return net(mel)

        return list(self._pool.map(run, self.networks))

    def _greedy(self, lp) -> tuple[list[int], list[tuple[str, int, int]]]:
        best = lp.argmax(dim=1).tolist()
        labels, segs, prev = [], [], 0
        for t, k in enumerate(best):
            if k != 0 and k != prev:
                labels.append(k)
                segs.append([self.classes[k], t, t])
            elif k != 0 and segs:
                segs[-1][2] = t
            prev = k
        f = SUBSAMPLE
        return labels, [(w, s * f, e * f + f - 1) for w, s, e in segs]

    def score(self, samples: np.ndarray) -> Scores:
        """Grammar-constrained decoding.  With several networks the scores are fused per alternative:
        the mean over networks of its CTC log-likelihood (a product of experts on whole phrases;
        averaging frame posteriors instead blurs spikes that are a frame apart, and measured worse:
        speech/NOTES.md, "a two-network ensemble").  Every network's greedy path is an alternative;
        the primary network's gives the free text and segments."""
        import torch

        lps = self.member_log_probs(samples)
        greedy = [self._greedy(lp) for lp in lps]
        free, segs = greedy[0]
        free_text = " ".join(self.classes[k] for k in free)
        phrase_texts = {p: i for i, (p, _) in enumerate(self.phrases)}
        partial_texts = set(self.partials)
        frees: dict[str, list[int]] = {}  # free-loop paths that are neither a phrase nor a partial
        for labels, _ in greedy:
            text = " ".join(self.classes[k] for k in labels)
            if labels and text not in phrase_texts and text not in partial_texts:
                frees.setdefault(text, labels)
        n = len(self.phrases) + len(self.partials)
        m = len(frees)
        # alternatives: every phrase, every partial phrase (the trie), then the free-loop paths and the
        # blank-only path (a handful: ctc_loss)
        width = max([1] + [len(v) for v in frees.values()])
        targets = torch.zeros((m + 1, width), dtype=torch.long)
        lengths = torch.zeros(m + 1, dtype=torch.long)
        for j, labels in enumerate(frees.values()):
            targets[j, : len(labels)] = torch.tensor(labels)
            lengths[j] = len(labels)
        member_ll = np.stack([self._member_scores(lp, targets, lengths) for lp in lps])
        ll = member_ll.mean(axis=0)
        post = _softmax(ll)
        by_command: dict[str, float] = {}
        best_phrase: dict[str, str] = {}
        for i, (p, c) in enumerate(self.phrases):
            key = c.canonical
            by_command[key] = by_command.get(key, 0.0) + float(post[i])
            if key not in best_phrase or post[i] > post[phrase_texts[best_phrase[key]]]:
                best_phrase[key] = p
        free_commands: dict[str, Command] = {}
        free_keys: list[str | None] = []  # the command each free-loop path means, if any
        none_post = float(post[len(self.phrases) : n].sum()) + float(post[n + m])  # partials, blank path
        for j, text in enumerate(frees):
            try:  # a free-loop path that still means a command ("<garbage> stop" is stop)
                c = self.language.parse(text)
            except CommandError:
                none_post += float(post[n + j])
                free_keys.append(None)
                continue
            by_command[c.canonical] = by_command.get(c.canonical, 0.0) + float(post[n + j])
            free_commands.setdefault(c.canonical, c)
            free_keys.append(c.canonical)
        key = max(by_command, key=by_command.__getitem__)
        n_frames = int(len(samples) // HOP)
        if by_command[key] < none_post:
            return Scores(None, free_text, 0.0, free_text, tuple(segs), n_frames)
        command = self.language.parse(best_phrase[key]) if key in best_phrase else free_commands[key]
        text = best_phrase.get(key, free_text)
        agreement = 1.0
        if len(lps) > 1:  # each network's own posterior of the fused command: its phrases and free paths
            means_key = np.zeros(ll.size, dtype=bool)
            means_key[: len(self.phrases)] = self._phrase_keys == key
            means_key[n : n + m] = [k == key for k in free_keys]
            agreement = float(min(_softmax(m_ll)[means_key].sum() for m_ll in member_ll))
        return Scores(command, text, by_command[key], free_text, tuple(segs), n_frames, agreement, by_command)

    def _member_scores(self, lp, targets, lengths) -> np.ndarray:
        """One network's log-likelihood of every alternative (float64), floored at FLOOR_NATS below its
        best, so that a phrase one network finds impossible is not -inf for the whole ensemble."""
        rest = self._ctc_scores(lp, targets, lengths).double().numpy()
        ll = np.concatenate([self._trie.log_likelihoods(lp), rest])
        return np.maximum(ll, ll.max() - FLOOR_NATS)

    @staticmethod
    def _ctc_scores(lp, targets, lengths):
        """Log-likelihood of every target sequence under one member's (frames, classes) log-probs."""
        import torch

        n_t, k = lp.shape[0], targets.shape[0]
        ll = -torch.nn.functional.ctc_loss(
            lp.unsqueeze(1).expand(n_t, k, lp.shape[1]),
            targets,
            torch.full((k,), n_t, dtype=torch.long),
            lengths,
            blank=0,
            reduction="none",
            zero_infinity=False,
        )
        return torch.nan_to_num(ll, nan=-1e9, neginf=-1e9)


class NeuralRecognizer:
    """The neural engine behind :class:`speech.pipeline.VoicePipeline` (same interface as
    GrammarRecognizer)."""

    def __init__(
        self, language: CommandLanguage, settings, sample_rate_hz: int = 16000, weights=None, decoder=None
    ):
        """``settings``: RecognizerSettings.  ``decoder``: an already built :class:`NeuralDecoder` (tests);
        otherwise the weights of ``weights`` or the settings are loaded.  ValueError names a missing
        or corrupt weights file, or a confusable-twin word that is not in the vocabulary."""
        self.language = language
        self.settings = settings  # RecognizerSettings
        n = settings.neural
        self.twins = confusable_twins(language, n.confusable_twins)
        if decoder is not None:
            self.decoder = decoder
            return
        path = Path(weights) if weights else (_weights_path(n.weights) if n.weights else DEFAULT_WEIGHTS)
        self.decoder = NeuralDecoder.load(
            path,
            language,
            sample_rate_hz,
            n.partial_alternatives,
            tuple(_weights_path(w) for w in n.ensemble_weights),
            n.frame_phases,
            n.decode_threads,
        )
        # the first torch call allocates and initialises kernels (~150 ms): not in the first command
        self.decoder.score(np.random.default_rng(0).standard_normal(sample_rate_hz).astype(np.float32) * 1e-3)

    def threshold(self, command: Command) -> float:
        """Confidence needed to accept ``command`` (asymmetric: stop lowest, motion highest)."""
        n = self.settings.neural
        return {
            "stop": n.min_confidence_stop,
            "motion": n.min_confidence_motion,
            "target": n.min_confidence,
            "control": n.min_confidence if n.min_confidence_control is None else n.min_confidence_control,
        }[threshold_class(command)]

    def twin_ratio(self, s: Scores) -> float:
        """The largest posterior of a confusable twin of ``s.command`` over the command's own (0 without)."""
        if s.command is None or not s.posteriors:
            return 0.0
        own = s.posteriors[s.command.canonical]
        return max(
            (s.posteriors.get(t, 0.0) / own for t in self.twins.get(s.command.canonical, ())), default=0.0
        )

    def recognize(self, samples: np.ndarray, raw: np.ndarray | None = None):
        """Decode and decide one utterance (n,) float32; never raises for odd audio content."""
        from speech.recognizer import Recognition

        t0 = time.perf_counter()
        n_frames = int(len(samples) // HOP)
        if n_frames < self.settings.min_frames:
            return Recognition(None, "", 0.0, "too_short", (), n_frames, (time.perf_counter() - t0) * 1000.0)
        s = self.decoder.score(np.asarray(samples, np.float32))
        n = self.settings.neural
        twin = self.twin_ratio(s)
        if s.command is None:
            reason = "no_hypothesis" if not s.free_text else _reject_reason(self.language, s.free_text)
            conf, command = 0.0, None
        elif s.confidence < self.threshold(s.command):
            reason, conf, command = "low_confidence", s.confidence, None
        elif s.command.kind is not CommandKind.STOP and twin >= n.max_twin_ratio:
            # "nine" may have been heard as "five"; a stop is never held back (a missed stop is worse)
            reason, conf, command = "confusable_twin", s.confidence, None
        elif s.command.kind is not CommandKind.STOP and s.member_agreement < n.min_member_agreement:
            reason, conf, command = "networks_disagree", s.confidence, None  # stop is never held back here
        else:
            reason, conf, command = "accepted", s.confidence, s.command
        return Recognition(
            command,
            s.text,
            conf,
            reason,
            s.segments,
            s.n_frames,
            (time.perf_counter() - t0) * 1000.0,
            s.member_agreement,
            twin,
        )


def threshold_class(command: Command) -> str:
    """Which of the neural engine's thresholds ``command`` takes: stop, motion (go, jogs), target or
    control (the other control words); speech.training.sweep decides offline with the same classes."""
    if command.kind is CommandKind.STOP:
        return "stop"
    if command.moves_arm:
        return "motion"
    return "target" if command.kind is CommandKind.TARGET else "control"


def confusable_twins(language: CommandLanguage, pairs) -> dict[str, tuple[str, ...]]:
    """For every command whose spoken phrase holds the first word of a pair of ``pairs``
    (``[speech.recognizer.neural] confusable_twins``), the commands (canonical forms) it becomes with
    that word replaced by the pair's second word: "alpha bravo five" (AB5) -> AB9 for (five, nine).

    Raises
    ------
    ValueError
        a word of a pair is not in the command vocabulary (named).
    """
    vocabulary = set(language.vocabulary())
    unknown = sorted({w for pair in pairs for w in pair} - vocabulary)
    if unknown:
        raise ValueError(
            f"[speech.recognizer.neural] confusable_twins: {', '.join(map(repr, unknown))} not in the "
            "command vocabulary"
        )
    out: dict[str, list[str]] = {}
    for text, command in phrases(language):
        words = text.split()
        for heard, meant in pairs:
            for i, w in enumerate(words):
                if w != heard:
                    continue
                try:
                    twin = language.parse(" ".join(words[:i] + [meant] + words[i + 1 :])).canonical
                except CommandError:
                    continue
                if twin != command.canonical and twin not in out.setdefault(command.canonical, []):
                    out[command.canonical].append(twin)
    return {k: tuple(v) for k, v in out.items()}


def _softmax(ll: np.ndarray) -> np.ndarray:
    p = np.exp(ll - ll.max())
    return p / p.sum()


def _reject_reason(language: CommandLanguage, text: str) -> str:
    try:
        language.parse(text)
    except CommandError as err:
        return err.code
    return "low_confidence"


def _weights_path(name: str) -> Path:
    """An ensemble member: a path, or a bare file name in speech/weights."""
    p = Path(name)
    return p if p.is_absolute() or p.parent != Path(".") else DEFAULT_WEIGHTS.parent / p
