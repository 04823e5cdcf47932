"""Training of the neural recognizer (speech/neural.py): `rtctl train-denoiser --only recognizer`.

Data (training voices and training noise seeds only; the benchmark's held-out
voices, noise seeds and out-of-grammar sentences are never used):

- clean utterances synthesised once, each by a random voice of the training
  pool (``[speech.training] recognizer_synthesisers``: the espeak-ng tuning
  voices, and optionally flite's and festival's voices, :func:`speech.training.synthesis.voices_of`;
  the shipped weights use espeak-ng only: the other synthesisers validated worse, speech/NOTES.md),
  speed 110-240 wpm and pitch 0-99, 3 in 4 resampled by 0.91-1.11 (vocal
  tract / speaker perturbation, :func:`perturb_tract`): commands of the language (60 %: half targets,
  half control phrases), out-of-grammar speech (15 %: ``TRAIN_SENTENCES`` and
  random strings of ``TRAIN_WORDS``, labelled ``<garbage>`` per word, with
  vocabulary words labelled as themselves), near misses of the short control
  words (5 % when ``recognizer_near_misses``, else out-of-grammar speech: ``NEAR_MISSES``,
  "shop", "top", "step" for stop; alone or next to a vocabulary word), partial grammar paths (10 %:
  random column / row / depth fragments, labelled with their words) and random
  strings of 1-3 vocabulary words (10 %: lone words such as "hide" or "next",
  wrong orders; the benchmark's partial commands are never drawn verbatim);
- mixed on the fly for every batch: robot noise (crops of pre-generated
  :func:`speech.training.robot_noise.robot_noise` segments with tuning-voice babble)
  at a random SNR of -8..25 dB (``recognizer_snr_min_db`` / ``_max_db``) or
  no noise (12 %), random leading noise (0.05-0.8 s) and trailing noise (so
  utterances start anywhere), random gain (-25..+3 dB), the -50 dBFS floor; 10 % of the examples are
  noise only (empty label sequence); SpecAugment-style masks on the log-mel features
  (two bands of up to 6 mels, two spans of up to 50 ms per example).

CTC loss, AdamW with a one-cycle schedule, gradient clipping.  torch runs
single-threaded with deterministic algorithms: same seed, same weights.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from rtctl.protocol.language import CONTROL_WORDS
from speech import neural
from speech.training.robot_noise import mix_at_snr, robot_noise
from speech.training.synthesis import (
    TUNING_VOICES,
    SynthesisError,
    Voice,
    missing_synthesisers,
    random_voice,
    synthesize,
    synthesize_many,
    voices_of,
)

log = logging.getLogger(__name__)

# out-of-grammar speech for training only (the benchmark uses speech.training.corpus.OUT_OF_GRAMMAR)
TRAIN_SENTENCES = [
    "could you adjust the table height",
    "the needle looks straight",
    "i need another drape",
    "where did you put the scissors",
    "the monitor is too dark",
    "we are running late today",
    "please note the time",
    "the catheter is in place",
    "check the blood pressure",
    "can somebody hold this",
    "the light is in my eyes",
    "move the screen a little",
    "that was the last one",
    "how many are left in the cartridge",
    "the scan looks clear",
    "lower the legs slowly",
    "keep still please",
    "is the sound working",
    "it is a bit cold in here",
    "thank you very much",
    "have you seen my glasses",
    "start the timer",
    "write that down please",
    "the battery is low",
    "we can begin when you are ready",
    "that is not what i meant",
    "he will be here soon",
    "the phone is ringing",
    "somebody forgot the gloves",
    "this one is broken",
    "any questions so far",
    "wash your hands first",
    "the second image is better",
    "put it on the tray",
    "can i have some water",
    "the patient feels fine",
    "make it quick",
    "everything is under control",
    "look at the screen",
    "i am not sure about that",
]
TRAIN_WORDS = (
    "table chair window paper water coffee doctor nurse patient morning evening tomorrow yesterday "
    "quick slow happy sorry thanks please maybe never always often later today number letter "
    "image screen needle cable sensor light sound music phone camera report dose chart sheet "
    "hand finger elbow shoulder knee body blood heart pulse pressure breath cough fever pain "
    "about above after again against because before behind between during except inside outside "
    "under until without where which while whole whose would should could might must shall "
    "something nothing everything anything someone everyone nobody somewhere little enough "
    "army alarm farm harm arms disarray gone going goal cancer council cancelled stopwatch shop "
    "stock top hop drop alphabet brave charles delta's echoes hotels indian killer limes mic "
    "lift lefty bright write fight upper download knock nest backup bag path's shower hidden "
    "seven's eighty ninety thirty forty fifty hundred thousand million first second third "
    "rowing column depth target hole plate guide robot motor engine power switch button"
).split()


# Words that sound like a short control word but are not one (labelled <garbage>): without them a
# lone look-alike decodes as the command it resembles.  Generic neighbours of each control word,
# chosen from the words, not from benchmark results; the benchmark's partial commands
# (speech.training.corpus.PARTIAL_COMMANDS, e.g. "show", "path") and their words are *not* here, so its
# out-of-grammar figure stays a test of words never trained on (tested).
NEAR_MISSES = {
    "stop": "shop top stock step spot shot stuff so stomp sock swap scope slot",
    "go": "no low grow goal goat gold ghost toe coat",
    "arm": "harm farm alarm art arc calm palm warm",
    "disarm": "dismal charm disown",
    "up": "cup pup app hub",
    "down": "town gown dawn dune brown drown round",
    "left": "lift loft laughed lest theft deft",
    "right": "write bright ride rice ripe white kite",
    "next": "text nest necks mix neck",
    "back": "pack black bag bat track sack buck",
    "cancel": "candle council channel handle castle",
    "confirm": "conform concern confine firm",
    "hide": "side wide height hi",
}
NEAR_MISS_WORDS = sorted({w for ws in NEAR_MISSES.values() for w in ws.split()})


def _near_miss(language, rng, targets=None) -> str:
    """A near miss alone (7 in 10) or next to a vocabulary word ("shop next", "alpha top")."""
    word = str(rng.choice(NEAR_MISS_WORDS))
    if rng.random() < 0.7:
        return word
    other = str(rng.choice(sorted(language.vocabulary())))
    return f"{word} {other}" if rng.random() < 0.5 else f"{other} {word}"


def _partial(language, rng, targets: list[str]) -> str:
    """A fragment of a target: column, column row, row depth, column depth, depth, a lone phrase word."""
    col, row, depth = str(rng.choice(targets)).split()
    kind = int(rng.integers(7))
    if kind == 4:  # one word of a two-word control phrase
        return str(rng.choice([w for p in CONTROL_WORDS if " " in p for w in p.split()]))
    if kind == 5:
        return f"{col} {row} {depth} {depth}"  # too long
    return [col, f"{col} {row}", f"{row} {depth}", depth, f"{col} {depth}", "", f"{col} {row} {row}"][kind]


def _vocabulary_string(language, rng, targets=None) -> str:
    """1-3 random vocabulary words (lone words, fragments, wrong orders: mostly not a command)."""
    words = sorted(language.vocabulary())
    return " ".join(str(w) for w in rng.choice(words, size=int(rng.integers(1, 4))))


def _oog(rng, near_misses: bool = True) -> str:
    if rng.random() < 0.5:
        return str(rng.choice(TRAIN_SENTENCES))
    words = TRAIN_WORDS + NEAR_MISS_WORDS if near_misses else TRAIN_WORDS
    return " ".join(rng.choice(words, size=int(rng.integers(1, 6))))


def emphasis_pools(
    language, words, phrases, key: str = "[speech.training] recognizer_emphasis_words"
) -> tuple[list[str], list[str]]:
    """The target and control phrases that contain one of ``words`` (``recognizer_emphasis_words``).

    Raises
    ------
    ValueError
        a word is not in the command vocabulary (named; every vocabulary word is in some phrase).
    """
    unknown = sorted(set(words) - set(language.vocabulary()))
    if unknown:
        raise ValueError(
            f"{key}: {', '.join(map(repr, unknown))} not in the command vocabulary"
        )
    chosen = set(words)
    hits = [(p, c) for p, c in phrases if chosen & set(p.split())]
    return [p for p, c in hits if c.column], [p for p, c in hits if not c.column]


def label(text: str, index: dict[str, int], garbage: int) -> list[int]:
    """Word ids of ``text``: vocabulary words as themselves, every other word ``<garbage>``."""
    return [index.get(w, garbage) for w in text.split()]


def tract_factor(rng) -> int:
    """Speaker perturbation drawn for one utterance: d of :func:`perturb_tract` (20 = none, 1 in 4)."""
    return 20 if rng.random() < 0.25 else int(rng.integers(18, 23))


def perturb_tract(x: np.ndarray, d: int) -> np.ndarray:
    """Speaker perturbation: resampled by 20/d, d in 18..22 (0.91-1.11: formants, pitch and tempo
    together, like a longer or shorter vocal tract), played at the original rate; d = 20: unchanged."""
    from scipy.signal import resample_poly

    return x if d == 20 else resample_poly(x, 20, d).astype(np.float32)


def synthesize_items(settings, language, n: int, rng, exclude: set[str]):
    """``n`` (int16 speech, text, label) clean utterances from the training voice pool.

    Raises
    ------
    speech.training.synthesis.SynthesisError
        a synthesiser of ``[speech.training] recognizer_synthesisers`` is not installed (named, with
        its Debian packages) or fails.
    """
    engines = settings.training.recognizer_synthesisers
    missing = missing_synthesisers(engines)
    if missing:
        raise SynthesisError(
            "the recognizer's training voices need " + "; ".join(missing) + ".  Install it, or leave it out "
            "of [speech.training] recognizer_synthesisers (the shipped weights were trained with "
            + ", ".join(engines) + ": another pool gives other weights)"
        )
    pool = voices_of(engines, settings.training.recognizer_espeak_variants)
    # the shipped recognizer.pt's mix without them: 20 % out-of-grammar speech, no near misses (same draws,
    # same weights)
    near = settings.training.recognizer_near_misses
    classes = neural.classes_for(language)
    index = {w: i for i, w in enumerate(classes)}
    garbage = index[neural.GARBAGE]
    all_phrases = neural.phrases(language)
    targets = [p for p, c in all_phrases if c.column]
    controls = [p for p, c in all_phrases if not c.column]
    emphasis = (
        settings.training.recognizer_emphasis_fraction if settings.training.recognizer_emphasis_words else 0.0
    )
    stressed = emphasis_pools(language, settings.training.recognizer_emphasis_words, all_phrases)
    plan = []  # (text, voice, tract factor): drawn first, then synthesised in one batch
    for k in range(n):
        r = k % 20
        if r < 12:  # commands: half targets, half control phrases
            drawn_from = targets if r % 2 == 0 else controls
            # an extra draw only with emphasis on: without it the shipped networks' draws are unchanged
            if emphasis > 0 and rng.random() < emphasis and stressed[r % 2]:
                drawn_from = stressed[r % 2]
            text = str(rng.choice(drawn_from))
        elif r < (15 if near else 16):
            text = _oog(rng, near)
        else:  # near misses, partial commands, random vocabulary strings (never a benchmark phrase verbatim)
            draw = _near_miss if r == 15 else _partial if r < 18 else _vocabulary_string
            text = draw(language, rng, targets)
            while text in exclude:
                text = draw(language, rng, targets)
        voice = Voice(str(rng.choice(pool)), int(rng.integers(110, 241)), int(rng.integers(0, 100)))
        plan.append((text, voice, tract_factor(rng)))
    speech = synthesize_many([(t, v) for t, v, _ in plan], settings.audio)
    items = []
    for (text, _, d), x in zip(plan, speech, strict=True):
        pcm = np.round(np.clip(perturb_tract(x, d), -1, 1) * 32767).astype(np.int16)
        items.append((pcm, text, label(text, index, garbage)))
    return items


def noise_bank(settings, n: int, seconds: float, seed: int):
    """``n`` robot-noise segments (training seeds: SeedSequence [seed, k], never a benchmark seed)."""
    rate = settings.audio.sample_rate_hz
    rng = np.random.default_rng([seed, 99])
    talkers = [synthesize(t, random_voice(rng, TUNING_VOICES), settings.audio) for t in TRAIN_SENTENCES[:12]]
    return [
        robot_noise(int(seconds * rate), rate, np.random.default_rng([seed, k]), talkers).astype(np.float32)
        for k in range(n)
    ]


def make_batch(
    items, idx, noises, rng, rate: int, floor_rms: float, snr_db: tuple[float, float] = (-8.0, 25.0)
):
    """Mix the clean items ``idx`` into one equal-length batch: (audio (B, n), labels, label lengths);
    each example's SNR is uniform in ``snr_db`` (dB; the same number of draws for any range, so the
    default range gives the shipped networks' batches exactly)."""
    b = len(idx)
    noise_only = rng.random(b) < 0.10
    leads = rng.uniform(0.05, 0.8, b)
    tails = rng.uniform(0.05, 0.5, b)
    speech = []
    for j, i in enumerate(idx):
        if noise_only[j]:
            speech.append(np.zeros(int(rng.uniform(0.3, 2.5) * rate), np.float32))
        else:
            speech.append(items[i][0].astype(np.float32) / 32767.0)
    length = max(int((leads[j] + tails[j]) * rate) + s.size for j, s in enumerate(speech))
    out = np.zeros((b, length), np.float32)
    labels, lengths = [], []
    for j, s in enumerate(speech):
        lead = int(leads[j] * rate)
        clean = np.zeros(length, np.float32)
        clean[lead : lead + s.size] = s
        snr = float(rng.uniform(*snr_db))
        noise = noises[int(rng.integers(len(noises)))]
        off = int(rng.integers(0, max(1, noise.size - length)))
        crop = noise[off : off + length]
        if crop.size < length:
            crop = np.resize(crop, length)
        if noise_only[j]:
            x = crop * 0.1 / 10 ** (snr / 20)
            labels.append([])
        else:
            x = clean if rng.random() < 0.12 else mix_at_snr(clean, crop, snr, rate)
            labels.append(items[idx[j]][2])
        x = x * 10 ** (rng.uniform(-25.0, 3.0) / 20)
        out[j] = np.clip(x + floor_rms * rng.standard_normal(length), -1, 1)
        lengths.append(len(labels[-1]))
    flat = [k for lab in labels for k in lab]
    return out, flat, lengths


def spec_augment(mel, rng, max_band: int = 6, max_frames: int = 5, masks: int = 2):
    """SpecAugment-style masking (in place) of (B, frames, bands) normalised log-mel: ``masks`` frequency
    bands of up to ``max_band`` mels and ``masks`` time spans of up to ``max_frames`` 10-ms frames per
    example set to 0 (the utterance mean after normalisation)."""
    b, n_t, n_f = mel.shape
    for j in range(b):
        for _ in range(masks):
            w = int(rng.integers(0, max_band + 1))
            f0 = int(rng.integers(0, n_f - w + 1))
            mel[j, :, f0 : f0 + w] = 0.0
            w = int(rng.integers(0, max_frames + 1))
            t0 = int(rng.integers(0, max(1, n_t - w + 1)))
            mel[j, t0 : t0 + w, :] = 0.0
    return mel


def train_recognizer(settings, language, seed: int, exclude: set[str] | None = None, progress=print):
    """Train the recognizer; returns (network, classes, hyper-parameters, report)."""
    import torch

    t = settings.training
    rate = settings.audio.sample_rate_hz
    rng = np.random.default_rng([seed, 1])
    t0 = time.perf_counter()
    items = synthesize_items(settings, language, t.recognizer_utterances, rng, exclude or set())
    noises = noise_bank(settings, max(8, min(200, t.recognizer_utterances // 16)), 6.0, seed)
    data_s = time.perf_counter() - t0
    progress(
        f"recognizer: {len(items)} utterances ({', '.join(t.recognizer_synthesisers)}) and {len(noises)} "
        f"noise segments in {data_s:.1f} s"
    )
    classes = neural.classes_for(language)
    hyper = {"hidden": t.recognizer_hidden, "channels": t.recognizer_channels}
    torch.manual_seed(seed)
    net = neural.build_network(len(classes), **hyper)
    opt = torch.optim.AdamW(net.parameters(), lr=t.recognizer_learning_rate, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=t.recognizer_learning_rate, total_steps=t.recognizer_steps, pct_start=0.15
    )
    order = np.argsort([it[0].size for it in items], kind="stable")  # batches of similar length
    bucket = max(t.recognizer_batch, 4 * t.recognizer_batch)
    floor_rms = 10 ** (settings.audio.noise_floor_dbfs / 20)
    net.train()
    losses = []
    t1 = time.perf_counter()
    for step in range(1, t.recognizer_steps + 1):
        start = int(rng.integers(0, max(1, len(order) - bucket + 1)))
        idx = rng.choice(
            order[start : start + bucket], size=min(t.recognizer_batch, len(order)), replace=False
        )
        audio, flat, lengths = make_batch(
            items, idx, noises, rng, rate, floor_rms, (t.recognizer_snr_min_db, t.recognizer_snr_max_db)
        )
        lp = net(spec_augment(neural.features(torch.from_numpy(audio), rate), rng))  # (B, T, C)
        n_t = lp.shape[1]
        loss = torch.nn.functional.ctc_loss(
            lp.transpose(0, 1),
            torch.tensor(flat, dtype=torch.long),
            torch.full((len(idx),), n_t, dtype=torch.long),
            torch.tensor(lengths, dtype=torch.long),
            blank=0,
            reduction="mean",
            zero_infinity=True,
        )
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
        opt.step()
        sched.step()
        losses.append(float(loss.item()))
        if step % 250 == 0 or step == t.recognizer_steps:
            progress(
                f"recognizer step {step}/{t.recognizer_steps}: CTC loss {np.mean(losses[-250:]):.3f} "
                f"({time.perf_counter() - t1:.0f} s)"
            )
    net.eval()
    report = {
        "utterances": len(items),
        "noise_segments": len(noises),
        "steps": t.recognizer_steps,
        "batch": t.recognizer_batch,
        "final_loss": float(np.mean(losses[-100:])),
        "parameters": int(sum(p.numel() for p in net.parameters())),
        "data_s": data_s,
        "fit_s": time.perf_counter() - t1,
        "hyper": hyper,
        "synthesisers": list(t.recognizer_synthesisers),
        "espeak_variants": t.recognizer_espeak_variants,
        "snr_db": [t.recognizer_snr_min_db, t.recognizer_snr_max_db],
        "emphasis_words": list(t.recognizer_emphasis_words),
        "emphasis_fraction": t.recognizer_emphasis_fraction,
        "voices": len(voices_of(t.recognizer_synthesisers, t.recognizer_espeak_variants)),
    }
    return net, classes, hyper, report
