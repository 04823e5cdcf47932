"""Fine-tuning the neural recognizer on real people plus synthetic speech: `rtctl train-denoiser --only
recognizer_real --real-data DIR`.

Starts from a shipped network (``[speech.training.real] start_from``, default recognizer.pt) and
trains on a mixture drawn for every batch:

- real recordings of the **train** part of the speaker split (:func:`speech.training.real_corpus.split_of`):
  control words as themselves, digits as depth words, every other word (yes, no, on, off, zero,
  front, other words, NATO words past the template) as ``<garbage>``; the NATO voice of
  :data:`speech.training.real_corpus.LETTER_SPEAKERS` (and its digits' speaker) is never trained on, because
  its letters are the benchmark's coordinate material in every part;
- real digits spliced after synthetic (espeak-ng) column and row words, 50-150 ms apart (the
  coordinates, whose letters have no real recording to learn from);
- synthetic utterances of :func:`speech.training.neural_train.synthesize_items` (every command, with the
  control words that have no real recording: arm, disarm, confirm, cancel, next, show / hide path).

Augmentation of every example: speaker perturbation (resampling by 0.91-1.11), a random EQ (a
second-order band-pass of random corners: telephone to full band), reverberation half the time (a
noise impulse response decaying with RT60 0.15-0.7 s), and the mixing of
:func:`speech.training.neural_train.make_batch` (gain, SNR, leading noise, noise only) with noise that is half
robot noise, half the train recordings' own non-speech stretches (real rooms and microphones).
"""

from __future__ import annotations

import time

import numpy as np

from rtctl.protocol.language import NATO
from speech import neural
from speech.neural import DEFAULT_WEIGHTS, _weights_path
from speech.training.neural_train import (
    label,
    make_batch,
    noise_bank,
    perturb_tract,
    spec_augment,
    synthesize_items,
    tract_factor,
)
from speech.training.real_corpus import (
    LETTER_SPEAKERS,
    kind_of,
    read_audio_file,
    read_manifest,
    room_noise,
    split_of,
    trim,
)
from speech.training.synthesis import TUNING_VOICES, Voice, synthesize_many


def real_items(folder, language, settings, progress=print):
    """(int16 speech, text, labels) of the train part's recordings, and their digits by word."""
    classes = neural.classes_for(language)
    index = {w: i for i, w in enumerate(classes)}
    garbage = index[neural.GARBAGE]
    # the NATO voice and the same person's digits (his other recording session)
    letter_people = set(LETTER_SPEAKERS) | {s.replace("-phonetic", "-roulette") for s in LETTER_SPEAKERS}
    items, digits, sources = [], [], set()
    for r in read_manifest(folder):
        if split_of(r.speaker) != "train" or r.speaker in letter_people or not r.transcript:
            continue
        x = read_audio_file(r.path, settings.audio)
        pcm = np.round(np.clip(x, -1, 1) * 32767).astype(np.int16)
        k = kind_of(language, r.transcript)
        text = r.transcript if r.transcript != "<none>" else "none"
        items.append((pcm, text, label(text, index, garbage)))
        sources.add(f"{r.source} ({r.license})")
        if k == "digit":
            digits.append((pcm, text))
    progress(f"real: {len(items)} train-part recordings ({len(digits)} digits)")
    return items, digits, sorted(sources)


def random_eq(x: np.ndarray, rate: int, rng) -> np.ndarray:
    """A random microphone / channel: second-order band-pass with corners 60-400 Hz and 3.4-7.5 kHz."""
    from scipy.signal import butter, sosfilt

    lo, hi = float(rng.uniform(60, 400)), float(rng.uniform(3400, min(7500, 0.47 * rate)))
    return sosfilt(butter(2, [lo, hi], btype="band", fs=rate, output="sos"), x).astype(np.float32)


def reverberate(x: np.ndarray, rate: int, rng) -> np.ndarray:
    """Convolution with a synthetic room response: direct sound plus decaying noise, RT60 0.15-0.7 s."""
    from scipy.signal import fftconvolve

    rt60 = float(rng.uniform(0.15, 0.7))
    n = int(rt60 * rate)
    t = np.arange(n) / rate
    h = rng.standard_normal(n) * np.exp(-6.9 * t / rt60) * float(rng.uniform(0.05, 0.4))
    h[0] = 1.0
    y = fftconvolve(x.astype(np.float64), h)[: x.size + n // 2]
    return (y / (np.max(np.abs(y)) + 1e-9) * np.max(np.abs(x))).astype(np.float32)


def augment(pcm: np.ndarray, rate: int, rng) -> np.ndarray:

    x = perturb_tract(pcm.astype(np.float32) / 32767.0, tract_factor(rng))
    if rng.random() < 0.7:
        x = random_eq(x, rate, rng)
    if rng.random() < 0.5:
        x = reverberate(x, rate, rng)
    return np.round(np.clip(x, -1, 1) * 32767).astype(np.int16)


def spliced_coordinate(language, letters: dict, digits, rate: int, rng):
    """A synthetic column and row word, then a real digit (50-150 ms gaps): (int16, text)."""
    col = NATO[ord(language.columns[int(rng.integers(len(language.columns)))]) - ord("A")]
    row = NATO[ord(language.rows[int(rng.integers(len(language.rows)))]) - ord("A")]
    dig, dtext = digits[int(rng.integers(len(digits)))]
    parts = [
        letters[col][int(rng.integers(len(letters[col])))],
        letters[row][int(rng.integers(len(letters[row])))],
        trim(dig.astype(np.float32) / 32767.0, rate),
    ]
    out = []
    for j, p in enumerate(parts):
        if j:
            out.append(np.zeros(int(rng.uniform(0.05, 0.15) * rate), np.float32))
        out.append(p / (np.max(np.abs(p)) + 1e-9) * 0.5)
    return np.round(np.concatenate(out) * 32767).astype(np.int16), f"{col} {row} {dtext}"


def fine_tune(settings, language, folder, seed: int, progress=print, checkpoint=None):
    """The fine-tuned network; returns (network, classes, hyper-parameters, report).

    ``checkpoint(network, classes, hyper, step)``, when given, is called every 50 steps (a long run on
    a loaded machine leaves usable weights behind)."""
    import torch

    r = settings.training.real
    rate = settings.audio.sample_rate_hz
    rng = np.random.default_rng([seed, 31])
    t0 = time.perf_counter()
    real, digits, sources = real_items(folder, language, settings, progress)
    synth = synthesize_items(settings, language, r.synthetic_utterances, rng, set())
    plan = [(w, Voice(str(rng.choice(TUNING_VOICES)), int(rng.integers(110, 241)), int(rng.integers(0, 100))))
            for w in NATO for _ in range(r.letter_takes)]
    letters: dict[str, list[np.ndarray]] = {}
    for (w, _), x in zip(plan, synthesize_many(plan, settings.audio), strict=True):
        letters.setdefault(w, []).append(x)
    noises = noise_bank(settings, 40, 6.0, seed)
    clips = [p.astype(np.float32) / 32767.0 for p, _, _ in real]
    noises += [room_noise(clips, rate, 6.0, np.random.default_rng([seed, k])) * 10.0 for k in range(40)]
    data_s = time.perf_counter() - t0
    progress(f"real fine-tuning data: {len(real)} real, {len(synth)} synthetic, {len(noises)} noise segments "
             f"in {data_s:.0f} s")

    start = _weights_path(r.start_from) if r.start_from else DEFAULT_WEIGHTS
    net, classes = neural._load_network(start)
    if classes != neural.classes_for(language):
        raise ValueError(f"{start}: its classes are not this language's vocabulary")
    index = {w: i for i, w in enumerate(classes)}
    garbage = index[neural.GARBAGE]
    state, _, hyper = neural.load_state(start)
    opt = torch.optim.AdamW(net.parameters(), lr=r.learning_rate, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=r.learning_rate, total_steps=r.steps, pct_start=0.1
    )
    floor_rms = 10 ** (settings.audio.noise_floor_dbfs / 20)
    net.train()
    losses = []
    t1 = time.perf_counter()
    b = settings.training.recognizer_batch
    for step in range(1, r.steps + 1):
        batch = []
        for _ in range(b):
            u = rng.random()
            if u < r.real_fraction:
                pcm, text, lab = real[int(rng.integers(len(real)))]
            elif u < r.real_fraction + r.spliced_fraction and digits:
                pcm, text = spliced_coordinate(language, letters, digits, rate, rng)
                lab = label(text, index, garbage)
            else:
                pcm, text, lab = synth[int(rng.integers(len(synth)))]
            batch.append((augment(pcm, rate, rng), text, lab))
        audio, flat, lengths = make_batch(batch, list(range(b)), noises, rng, rate, floor_rms,
                                          (r.snr_min_db, r.snr_max_db))
        lp = net(spec_augment(neural.features(torch.from_numpy(audio), rate), rng))
        n_t = lp.shape[1]
        loss = torch.nn.functional.ctc_loss(
            lp.transpose(0, 1), torch.tensor(flat, dtype=torch.long), torch.full((b,), n_t, dtype=torch.long),
            torch.tensor(lengths, dtype=torch.long), blank=0, reduction="mean", zero_infinity=True,
        )
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
        opt.step()
        sched.step()
        losses.append(float(loss.item()))
        if checkpoint is not None and step % 50 == 0 and step < r.steps:
            net.eval()
            checkpoint(net, classes, hyper, step)
            net.train()
        if step % 25 == 0 or step == r.steps:
            progress(f"recognizer_real step {step}/{r.steps}: CTC loss {np.mean(losses[-25:]):.3f} "
                     f"({time.perf_counter() - t1:.0f} s)")
    net.eval()
    report = {
        "start_from": start.name,
        "real_recordings": len(real),
        "real_part": "train",
        "synthetic_utterances": len(synth),
        "noise_segments": len(noises),
        "steps": r.steps,
        "batch": b,
        "final_loss": float(np.mean(losses[-100:])),
        "parameters": int(sum(p.numel() for p in net.parameters())),
        "data_s": data_s,
        "fit_s": time.perf_counter() - t1,
        "hyper": hyper,
        "settings": r.model_dump(),
        "corpora": sources,  # train part of the speaker split only
    }
    del state
    return net, classes, hyper, report
