"""Command words from a frozen speech embedding trained on real speech, plus a small classifier.

Why: every network of this project learnt from espeak-ng voices (and minutes of real speech), and
on real people it hears 30-60 % of the control words.  Google's ``speech_embedding`` model (Apache
2.0, trained on a large amount of real speech; arXiv 2002.01322) maps 76 log-mel frames (~775 ms)
to a 96-dimensional vector every 80 ms; openWakeWord shows that a small classifier on these frozen
vectors, trained on few or synthetic examples, generalises to unseen speakers.

Where the two models come from: the PyPI wheel ``openwakeword==0.4.0`` ships them as
``openwakeword/resources/models/melspectrogram.onnx`` (an ONNX export of a fixed torch log-mel,
32 bands) and ``embedding_model.onnx`` (openWakeWord's re-implementation of Google's model).  They
are read from the installed package with ``onnxruntime``; nothing is downloaded, openWakeWord's own
code is never imported (its wake-word models, CC BY-NC-SA 4.0, are never loaded).  Licence: see the
README's credits (the embedding derives from an Apache-2.0 model; openWakeWord's README puts "all
included pre-trained models" under CC BY-NC-SA 4.0 without naming these two, an open question there).

Decision (:class:`EmbeddingRecognizer`): the classifier names one of the control phrases,
``<coordinate>`` (an utterance shaped like "alpha bravo three"), ``<garbage>`` (any other speech) or
``<noise>``.  A control word is accepted when its posterior (phrases of one command add up: go and
confirm) reaches its threshold (go / confirm, which starts the arm, has its own); stop is accepted at a
lower threshold whatever else wins (a missed stop is worse than a false one).  Optionally
(``min_confidence_agreed`` < 1, off by default) a control word below its threshold but at least that
is accepted when pocketsphinx's grammar decode of the same audio names the same command; never go /
confirm.  A coordinate is decided only when the classifier says ``<coordinate>``: pocketsphinx's
grammar decode (its acoustic model is trained on real speech) names it, accepted when the word
verifier agrees with each of its words.  With the coordinate reader on (``reader``, off by default;
``speech.coordinate_reader``: a CTC network over the same embeddings with a posterior over every
coordinate of the template), the reader's coordinate is accepted instead when pocketsphinx heard the
same one, or on the reader alone when it is sure enough.
"""

from __future__ import annotations

import importlib.util
import logging
import time
from pathlib import Path

import numpy as np

from rtctl.protocol.language import (
    CONTROL_WORDS,
    NATO,
    NUMBER_WORDS,
    Command,
    CommandError,
    CommandKind,
    CommandLanguage,
)

COORDINATE = "<coordinate>"
GARBAGE = "<garbage>"
NOISE = "<noise>"
EMBED_DIM = 96
MEL_FRAMES = 76  # the embedding model's window: 76 x 10 ms log-mel frames
MEL_STEP = 8  # one embedding every 8 mel frames (80 ms)
MIN_SAMPLES = 16000  # shorter audio is padded with the floor to 1 s (a few embeddings at least)
FLOOR_HEAD = 1600  # the first 100 ms (pre-roll, a file's lead) give the level of the padding floor
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "embedding_classifier.pt"
log = logging.getLogger(__name__)
INSTALL_HINT = "pip install 'openwakeword==0.4.0' onnxruntime (the speech extra: pip install -e '.[speech]')"


def classes() -> list[str]:
    """The classifier's outputs: every control phrase (sorted), then coordinate, garbage, noise."""
    return sorted(CONTROL_WORDS) + [COORDINATE, GARBAGE, NOISE]


def label_of(language: CommandLanguage, text: str) -> str:
    """The class of a transcript: a control phrase, ``<coordinate>`` (parses to a target), ``<garbage>``
    (anything else, "" included)."""
    if text in CONTROL_WORDS:
        return text
    try:
        cmd = language.parse(text) if text else None
    except CommandError:
        return GARBAGE
    return COORDINATE if cmd is not None and cmd.kind is CommandKind.TARGET else GARBAGE


def model_dir() -> Path:
    """The folder of the installed openwakeword package's ONNX models (its code is not imported)."""
    spec = importlib.util.find_spec("openwakeword")
    if spec is None or not spec.submodule_search_locations:
        raise ValueError(f"the embedding engine needs openwakeword's feature models: {INSTALL_HINT}")
    d = Path(list(spec.submodule_search_locations)[0]) / "resources" / "models"
    for name in ("melspectrogram.onnx", "embedding_model.onnx"):
        if not (d / name).is_file():
            raise ValueError(f"{d / name} missing (openwakeword other than 0.4.0?): {INSTALL_HINT}")
    return d


class SpeechEmbedding:
    """16 kHz float audio -> (frames, 96) speech embeddings (one every 80 ms), on one CPU thread."""

    def __init__(self, folder: Path | None = None, threads: int = 1):
        try:
            import onnxruntime as ort
        except ImportError:
            raise ValueError(f"the embedding engine needs onnxruntime: {INSTALL_HINT}") from None
        d = folder or model_dir()
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        cpu = ["CPUExecutionProvider"]
        self._mel = ort.InferenceSession(str(d / "melspectrogram.onnx"), opts, providers=cpu)
        self._emb = ort.InferenceSession(str(d / "embedding_model.onnx"), opts, providers=cpu)
        self._mel_in = self._mel.get_inputs()[0].name
        self._emb_in = self._emb.get_inputs()[0].name

    def mel(self, x: np.ndarray) -> np.ndarray:
        """(n,) float audio in [-1, 1] -> (frames, 32) log-mel, scaled as the embedding model expects."""
        pcm = (np.asarray(x, np.float32) * 32767.0)[None, :]  # the models take int16-scaled samples
        m = np.squeeze(self._mel.run(None, {self._mel_in: pcm})[0], axis=(0, 1))
        return m / 10.0 + 2.0  # openWakeWord's scaling of this export (its training matched it)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        m = self.mel(centre_in_floor(np.asarray(x, np.float32), MIN_SAMPLES))
        starts = range(0, m.shape[0] - MEL_FRAMES + 1, MEL_STEP)
        windows = np.stack([m[s : s + MEL_FRAMES] for s in starts])[..., None].astype(np.float32)
        return self._emb.run(None, {self._emb_in: windows})[0].reshape(len(windows), EMBED_DIM)


def centre_in_floor(x: np.ndarray, n_samples: int) -> np.ndarray:
    """``x`` (n,) float32 centred in ``n_samples`` of white noise at the RMS of its first 100 ms (its
    own background); ``x`` itself when it is that long already.  Deterministic for a length."""
    if x.size >= n_samples:
        return x
    head = x[: min(x.size, FLOOR_HEAD)].astype(np.float64)
    floor = float(np.sqrt(np.mean(head**2))) if x.size else 3e-3
    pad = np.random.default_rng(x.size).standard_normal(n_samples - x.size).astype(np.float32)
    half = pad.size // 2
    return np.concatenate([pad[:half] * floor, x, pad[half:] * floor])


def build_classifier(n_classes: int, width: int = 128, dropout: float = 0.2):
    """(batch, frames, 96) embeddings + (batch, frames) mask -> (batch, n_classes) logits.

    Per-frame linear layer, one convolution over 3 frames (240 ms), then max and mean over the
    utterance's frames: any length of utterance, any position of the word in it."""
    import torch

    class EmbeddingClassifier(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("mean", torch.zeros(EMBED_DIM))
            self.register_buffer("std", torch.ones(EMBED_DIM))
            self.inp = torch.nn.Linear(EMBED_DIM, width)
            self.conv = torch.nn.Conv1d(width, width, 3, padding=1)
            self.head = torch.nn.Sequential(
                torch.nn.Linear(2 * width, width), torch.nn.ReLU(), torch.nn.Dropout(dropout),
                torch.nn.Linear(width, n_classes),
            )
            self.drop = torch.nn.Dropout(dropout)

        def forward(self, emb, mask):
            h = torch.relu(self.inp(self.drop((emb - self.mean) / self.std)))
            h = torch.relu(self.conv(h.transpose(1, 2))).transpose(1, 2)
            m = mask.unsqueeze(-1)
            top = h.masked_fill(~m, -1e4).max(dim=1).values
            avg = (h * m).sum(dim=1) / m.sum(dim=1).clamp(min=1)
            return self.head(torch.cat([top, avg], dim=-1))

    return EmbeddingClassifier()


WORD_CONTEXT = 3  # embeddings around a word's centre the word verifier sees (3 x 80 ms steps)
OTHER = "<other>"


def coordinate_words(language: CommandLanguage) -> list[str]:
    """The word verifier's classes: the language's letter and depth words, then ``<other>``."""
    return _coordinate_words(language) + [OTHER]


def _coordinate_words(language: CommandLanguage) -> list[str]:
    keep = {NATO[ord(c) - ord("A")] for c in set(language.columns) | set(language.rows)}
    keep |= {NUMBER_WORDS[d] for d in range(1, language.n_depths + 1)}
    return sorted(w for w in language.vocabulary() if w in keep)


def word_window(embeddings: np.ndarray, centre_frame: float) -> np.ndarray:
    """The WORD_CONTEXT embeddings centred on a 10 ms frame (edges repeated), flattened."""
    n = embeddings.shape[0]
    i = int(round((centre_frame - MEL_FRAMES / 2) / MEL_STEP))
    idx = np.clip(np.arange(i - WORD_CONTEXT // 2, i + WORD_CONTEXT // 2 + 1), 0, n - 1)
    return embeddings[idx].reshape(-1)


def build_word_classifier(n_classes: int, width: int = 128, dropout: float = 0.2):
    """WORD_CONTEXT x 96 embeddings around one word -> (batch, n_classes) logits."""
    import torch

    class WordClassifier(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("mean", torch.zeros(WORD_CONTEXT * EMBED_DIM))
            self.register_buffer("std", torch.ones(WORD_CONTEXT * EMBED_DIM))
            self.body = torch.nn.Sequential(
                torch.nn.Dropout(dropout), torch.nn.Linear(WORD_CONTEXT * EMBED_DIM, width), torch.nn.ReLU(),
                torch.nn.Dropout(dropout), torch.nn.Linear(width, n_classes),
            )

        def forward(self, x):
            return self.body((x - self.mean) / self.std)

    return WordClassifier()


def save_classifier(path, net, class_names: list[str], hyper: dict, report: dict, words=None,
                    members=()) -> None:
    """Both networks in one file; ``words``: (word network, its classes, its hyper-parameters) or None;
    ``members``: more classifiers of the same classes and hyper-parameters, averaged with ``net``."""
    import torch

    blob = {"state": net.state_dict(), "classes": list(class_names), "hyper": dict(hyper), "report": report}
    if members:
        blob["members"] = [m.state_dict() for m in members]
    if words is not None:
        blob["words"] = {"state": words[0].state_dict(), "classes": list(words[1]), "hyper": dict(words[2])}
    torch.save(blob, path)


def average_classifier(nets):
    """One module whose logits are the log of its members' mean posteriors (softmax of them = the mean):
    any caller of a single classifier takes it unchanged."""
    import torch

    class AveragedClassifier(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.members = torch.nn.ModuleList(nets)

        def forward(self, emb, mask):
            p = torch.stack([torch.softmax(m(emb, mask), dim=-1) for m in self.members]).mean(dim=0)
            return torch.log(p.clamp(min=1e-12))

    return AveragedClassifier()


def load_classifier(path):
    """(network in eval mode, classes, report, (word network, word classes) or None); a file with
    ``members`` gives their average (:func:`average_classifier`).  ValueError names a missing or corrupt
    file."""
    import torch

    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        nets = []
        for state in [blob["state"], *blob.get("members", [])]:
            nets.append(build_classifier(len(blob["classes"]), **blob["hyper"]))
            nets[-1].load_state_dict(state)
        net = nets[0] if len(nets) == 1 else average_classifier(nets)
        words = None
        if "words" in blob:
            w = blob["words"]
            wnet = build_word_classifier(len(w["classes"]), **w["hyper"])
            wnet.load_state_dict(w["state"])
            wnet.eval()
            words = (wnet, list(w["classes"]))
    except FileNotFoundError:
        raise ValueError(f"embedding classifier weights {path} missing; make them with "
                         "`rtctl train-denoiser --only embedding --real-data DIR`") from None
    except Exception as exc:  # torch raises assorted types (UnpicklingError, RuntimeError, KeyError ...)
        raise ValueError(f"cannot load embedding classifier {path}: {exc}") from None
    net.eval()
    return net, list(blob["classes"]), dict(blob.get("report", {})), words


def posteriors(net, embeddings: np.ndarray) -> np.ndarray:
    """(frames, 96) -> (n_classes,) posteriors."""
    import torch

    with torch.no_grad():
        e = torch.from_numpy(np.asarray(embeddings, np.float32))[None]
        logits = net(e, torch.ones(e.shape[:2], dtype=torch.bool))
        return torch.softmax(logits[0], dim=-1).numpy()


def agreement_may_accept(command: Command) -> bool:
    """Whether pocketsphinx's agreement may accept ``command`` below its own threshold: not go / confirm,
    which starts the arm (a jog or a display command only changes the pending goal or the view), and
    not stop, which never waits for it."""
    return command.kind not in (CommandKind.GO, CommandKind.STOP)


def threshold_kind(command: Command) -> str:
    """Which threshold a command is held to: ``stop``; ``go`` (go / confirm: the one command that
    starts the arm); ``motion`` (the jogs, which shift the pending goal); ``target``; ``control``."""
    if command.kind is CommandKind.STOP:
        return "stop"
    if command.kind is CommandKind.GO:
        return "go"
    if command.moves_arm:
        return "motion"
    return "target" if command.kind is CommandKind.TARGET else "control"


class EmbeddingRecognizer:
    """The ``embedding`` engine (same interface as the other engines: ``recognize``, ``language``)."""

    def __init__(self, language: CommandLanguage, settings, sample_rate_hz: int = 16000, coordinates=None):
        """``settings``: RecognizerSettings (its ``embedding`` section); ``coordinates``: an object with
        ``decode(samples) -> (text, segments, frames)`` (default: pocketsphinx's grammar decoder).
        ValueError: missing package, model or weights."""
        if sample_rate_hz != 16000:
            raise ValueError(f"the embedding engine runs at 16000 Hz, not {sample_rate_hz}")
        self.language = language
        self.settings = settings
        e = settings.embedding
        path = Path(e.weights) if e.weights else DEFAULT_WEIGHTS
        if not path.is_absolute() and path.parent == Path("."):
            path = DEFAULT_WEIGHTS.parent / path
        self.net, self.classes, _, self.words = load_classifier(path)
        if self.classes != classes():
            raise ValueError(f"{path}: its classes are not the control phrases + coordinate/garbage/noise")
        self.embed = SpeechEmbedding()
        self.reader = None
        if e.reader:
            from speech.coordinate_reader import CoordinateReader

            reader_path = Path(e.reader)
            if not reader_path.is_absolute() and reader_path.parent == Path("."):
                reader_path = DEFAULT_WEIGHTS.parent / reader_path
            self.reader = CoordinateReader(reader_path, language)
        self._coordinates = coordinates
        self._rate = sample_rate_hz
        stop = language.parse("stop").canonical
        self._stop_classes = [i for i, name in enumerate(self.classes)
                              if name in CONTROL_WORDS and language.parse(name).canonical == stop]
        if self._coordinates is None:  # built now: the first coordinate must not wait for its model to load
            from speech.recognizer import GrammarRecognizer

            self._coordinates = GrammarRecognizer(
                language, settings, sample_rate_hz, verify=False,
                lattice_rescoring=settings.embedding.coordinate_lattice_rescoring,
            )
        self.recognize(np.random.default_rng(0).standard_normal(sample_rate_hz).astype(np.float32) * 1e-3)

    def word_agreement(self, emb: np.ndarray, segments, lead_frames: float = 0.0) -> float:
        """The smallest posterior the word verifier gives each word the decoder heard, at its place
        (1.0 without a word verifier in the weights); ``lead_frames``: 10 ms frames of padding the
        embeddings have before the decoded audio."""
        if self.words is None:
            return 1.0
        import torch

        net, names = self.words
        rows, want = [], []
        for word, start, end in segments:
            if word not in names:
                return 0.0
            rows.append(word_window(emb, lead_frames + (start + end) / 2.0))
            want.append(names.index(word))
        if not rows:
            return 0.0
        with torch.no_grad():
            q = torch.softmax(net(torch.from_numpy(np.stack(rows).astype(np.float32))), dim=-1).numpy()
        return float(min(q[k, j] for k, j in enumerate(want)))

    def _decoder_names(self, samples: np.ndarray, command: Command, decoded=None) -> bool:
        """Whether pocketsphinx's grammar decode of ``samples`` is ``command`` (the whole hypothesis)."""
        text, _, _ = self._decode(samples, decoded)
        try:
            heard = self.language.parse(text) if text else None
        except CommandError:
            return False
        return heard is not None and heard.canonical == command.canonical

    def _read_coordinate(self, emb: np.ndarray, decoded: Command | None, text: str, evidence: tuple):
        """The coordinate reader's decision: (command or None, text, reason, evidence).

        Accepted when pocketsphinx's hypothesis ``decoded`` is the reader's best and the reader gives it
        ``min_confidence_reader_agreed``, or alone at ``min_confidence_reader``."""
        e = self.settings.embedding
        reading = self.reader.read(emb)
        agrees = decoded is not None and decoded.canonical == reading.canonical
        evidence = (*evidence, ("reader_posterior", reading.posterior), ("reader_agrees", float(agrees)),
                    ("reader_coordinate", reading.canonical))
        threshold = e.min_confidence_reader_agreed if agrees else e.min_confidence_reader
        if reading.posterior >= threshold:
            command = self.language.parse(reading.canonical)
            return command, self.language.spoken(command), "accepted", evidence
        return None, text, ("reader_unsure" if agrees else "readers_disagree"), evidence

    def threshold(self, command: Command) -> float:
        e = self.settings.embedding
        by_kind = {"stop": e.min_confidence_stop, "go": e.min_confidence_go,
                   "motion": e.min_confidence_motion,
                   "target": e.min_confidence_target, "control": e.min_confidence_control}
        return by_kind[threshold_kind(command)]

    def open_grammar_stream(self, start_sample: int = 0):
        """A pocketsphinx grammar decode to feed while the utterance is spoken, for ``recognize(decoded=)``
        (``start_sample``: where its audio starts in the caller's stream); None when the coordinate
        decoder cannot stream."""
        opener = getattr(self._coordinates, "open_stream", None)
        return opener(start_sample) if opener is not None else None

    def _decode(self, x: np.ndarray, decoded) -> tuple[str, list, int]:
        if decoded is not None:
            try:
                return decoded()
            except RuntimeError as exc:  # pocketsphinx refused the stream: decode the utterance whole
                log.warning("grammar stream failed (%s); decoding the utterance whole", exc)
        return self._coordinates.decode(x)

    def _padded(self, x: np.ndarray) -> np.ndarray:
        return centre_in_floor(x, int(round(self.settings.embedding.min_utterance_s * self._rate)))

    def stop_posterior(self, samples: np.ndarray) -> float:
        """P(stop) of (n,) float32 audio by the classifier alone (phrases that mean stop add up), padded
        as :meth:`recognize` pads it: the speech node's early stop asks this of an utterance still being
        spoken.  0.0 for audio shorter than ``min_frames``."""
        x = np.asarray(samples, np.float32)
        if x.size // 160 < self.settings.min_frames:
            return 0.0
        p = posteriors(self.net, self.embed(self._padded(x)))
        return float(sum(p[i] for i in self._stop_classes))

    def recognize(self, samples: np.ndarray, raw: np.ndarray | None = None, decoded=None):
        """Decide one utterance (n,) float32; never raises for odd audio content.

        ``decoded``: None, or a callable giving pocketsphinx's grammar decode (words, segments, frames) of
        exactly ``samples``, made while they were spoken (:meth:`open_grammar_stream`); called only when
        the decision needs the decoder."""
        from speech.recognizer import Recognition

        t0 = time.perf_counter()
        x = np.asarray(samples, np.float32)
        n_frames = int(x.size // 160)
        if n_frames < self.settings.min_frames:
            return Recognition(None, "", 0.0, "too_short", (), n_frames, (time.perf_counter() - t0) * 1000.0)
        # a short word as the endpointer cuts it (pre-roll + word + hangover) would give the embedding
        # one or two windows; the classifier learnt words with floor around them (min_utterance_s).
        # pocketsphinx decodes the utterance as it came; its word times are shifted onto the padding.
        padded = self._padded(x)
        lead_frames = (padded.size - x.size) // 2 / 160.0
        emb = self.embed(padded)
        p = posteriors(self.net, emb)
        scores: dict[str, float] = {}  # control phrases of one command add up (go, confirm)
        phrase_of: dict[str, str] = {}
        for name, q in zip(self.classes, p, strict=True):
            key = self.language.parse(name).canonical if name in CONTROL_WORDS else name
            scores[key] = scores.get(key, 0.0) + float(q)
            phrase_of.setdefault(key, name)
        evidence = tuple((f"p_{name}", float(q)) for name, q in zip(self.classes, p, strict=True))
        best = max(scores, key=scores.__getitem__)
        best = phrase_of[best]  # a control phrase, or coordinate / garbage / noise
        text = best if best in CONTROL_WORDS else ""
        segs, command, conf, reason = (), None, 0.0, "low_confidence"
        stop_cmd = self.language.parse("stop")
        if scores[stop_cmd.canonical] >= self.settings.embedding.min_confidence_stop:
            command, conf, text, reason = stop_cmd, scores[stop_cmd.canonical], "stop", "accepted"
        elif best in CONTROL_WORDS:
            cmd = self.language.parse(best)
            conf = scores[cmd.canonical]
            if conf >= self.threshold(cmd):
                command, reason = cmd, "accepted"
            elif agreement_may_accept(cmd) and conf >= self.settings.embedding.min_confidence_agreed:
                # unsure: a second acoustic model, trained on other real speech, must hear the same command
                agrees = self._decoder_names(x, cmd, decoded)
                evidence = (*evidence, ("decoder_agrees", float(agrees)))
                if agrees:
                    command, reason = cmd, "accepted"
        elif best == COORDINATE:
            conf = float(p[self.classes.index(COORDINATE)])
            text, seg_list, _ = self._decode(x, decoded)
            segs = tuple(seg_list)
            try:
                cmd = self.language.parse(text) if text else None
            except CommandError as err:
                cmd, reason = None, err.code
            e = self.settings.embedding
            if cmd is None and self.reader is not None and text and conf >= e.min_confidence_target:
                # pocketsphinx heard no whole coordinate; the reader alone may still read one
                command, text, _, evidence = self._read_coordinate(emb, None, text, evidence)
                reason, segs = ("accepted" if command is not None else reason), ()
            elif cmd is None:
                reason = reason if text else "no_hypothesis"
            elif cmd.kind is not CommandKind.TARGET:
                reason = "not_a_target"  # the classifier heard a coordinate, the decoder a control word
            elif conf < self.settings.embedding.min_confidence_target:
                reason = "low_confidence"  # a coordinate, but below the target threshold
            elif self.reader is not None:
                command, text, reason, evidence = self._read_coordinate(emb, cmd, text, evidence)
                if command is None or command.canonical != cmd.canonical:
                    segs = ()  # pocketsphinx's word times belong to its own hypothesis
            else:
                word_conf = self.word_agreement(emb, segs, lead_frames)
                evidence = (*evidence, ("word_agreement", word_conf))
                if word_conf >= self.settings.embedding.min_word_agreement:
                    command, reason = cmd, "accepted"
                else:
                    reason = "words_disagree"
        else:
            reason = "no_command" if best == GARBAGE else "noise"
        return Recognition(command, text, conf, reason, segs, n_frames, (time.perf_counter() - t0) * 1000.0,
                           evidence=evidence)
