"""Training the embedding engine's classifier: `rtctl train-denoiser --only embedding --real-data DIR`.

The speech embedding (speech/embedding.py) stays frozen; only the small classifier learns, from
embeddings computed once for every augmented example:

- real recordings of the **train** part of the speaker split (:func:`speech.training.real_corpus.split_of`):
  control words as themselves; yes / no / on / off / zero / front / other words / a few hundred lone
  digits as ``<garbage>``.  The NATO voice of :data:`speech.training.real_corpus.LETTER_SPEAKERS` (and the
  same person's digits) is never trained on: its letters are the benchmark's coordinate material;
- ``<coordinate>``: synthetic (espeak-ng) column and row words then a real train-part digit, 50-150
  ms apart, and fully synthetic coordinates;
- synthetic control words (every phrase, so also arm, disarm, confirm, cancel, next, back, show /
  hide path, which have no real train recording) from the tuning voices;
- synthetic ``<garbage>``: out-of-grammar sentences and words, near misses of the control words,
  partial commands and lone vocabulary words that are no command (never a benchmark phrase);
- ``<noise>``: robot noise and the train recordings' own non-speech stretches.

Every example is rendered ``takes`` times: speaker perturbation, random EQ and reverberation
(speech/training/real_train.py), a random level, 0.15-0.45 s of floor before and after (the endpointer's
pre-roll and hangover), and noise at 0-30 dB three times in four (half robot noise, half real rooms).
"""

from __future__ import annotations

import time

import numpy as np

from rtctl.protocol.language import CONTROL_WORDS, NATO, NUMBER_WORDS
from speech.embedding import (
    COORDINATE,
    NOISE,
    OTHER,
    SpeechEmbedding,
    build_classifier,
    build_word_classifier,
    classes,
    coordinate_words,
    label_of,
    word_window,
)
from speech.training import corpus
from speech.training.neural_train import (
    _near_miss,
    _oog,
    _partial,
    _vocabulary_string,
    noise_bank,
    perturb_tract,
    tract_factor,
)
from speech.training.real_corpus import place, room_noise, trim
from speech.training.real_train import augment, real_items, spliced_coordinate
from speech.training.robot_noise import mix_at_snr
from speech.training.synthesis import TUNING_VOICES, Voice, synthesize_many


def _render(pcm, rate, rng, noises, floor_dbfs, plain: bool = False):
    """One augmented take of int16 speech: float32 audio with floor padding and maybe noise."""
    x = (pcm if plain else augment(pcm, rate, rng)).astype(np.float32) / 32767.0
    x = x / (np.max(np.abs(x)) + 1e-9) * 10 ** (rng.uniform(-30.0, -1.0) / 20)
    x = place(x, rate, float(rng.uniform(0.15, 0.45)), float(rng.uniform(0.15, 0.45)), floor_dbfs)
    if not plain and rng.random() < 0.75:
        noise = noises[int(rng.integers(len(noises)))]
        off = int(rng.integers(0, max(1, noise.size - x.size)))
        x = mix_at_snr(x, np.resize(noise[off : off + x.size], x.size), float(rng.uniform(0.0, 30.0)), rate)
    return np.clip(x, -1, 1).astype(np.float32)


def _noise_take(noises, rate, rng, floor_dbfs):

    noise = noises[int(rng.integers(len(noises)))]
    n = int(rng.uniform(0.5, 1.8) * rate)
    off = int(rng.integers(0, max(1, noise.size - n)))
    x = np.resize(noise[off : off + n], n)
    x = x / (np.sqrt(np.mean(x.astype(np.float64) ** 2)) + 1e-9) * 10 ** (rng.uniform(-55.0, -15.0) / 20)
    return place(x.astype(np.float32), rate, 0.3, 0.3, floor_dbfs)


def synthetic_items(settings, language, rng, takes_per_phrase: int, n_garbage: int, n_coordinates: int):
    """(int16, class) synthetic utterances: control phrases, garbage, coordinates; and letters by word."""
    def voice():
        return Voice(str(rng.choice(TUNING_VOICES)), int(rng.integers(110, 241)), int(rng.integers(0, 100)))

    excluded = set(corpus.PARTIAL_COMMANDS) | set(corpus.OUT_OF_GRAMMAR) | {""}  # benchmark phrases
    targets = [language.spoken(c) for c in language.all_commands() if c.column]
    plan = [(p, voice()) for p in sorted(CONTROL_WORDS) for _ in range(takes_per_phrase)]
    draws = (_oog, _near_miss, _partial, _vocabulary_string)
    while len(plan) < len(CONTROL_WORDS) * takes_per_phrase + n_garbage:
        k = int(rng.integers(len(draws)))
        text = draws[k](rng, True) if k == 0 else draws[k](language, rng, targets)
        if text in excluded or label_of(language, text) != "<garbage>":
            continue
        plan.append((text, voice()))
    plan += [(str(rng.choice(targets)), voice()) for _ in range(n_coordinates)]
    letters_plan = [(w, voice()) for w in NATO for _ in range(4)]
    audio = synthesize_many(plan + letters_plan, settings.audio)
    items = []
    for (text, _), x in zip(plan, audio[: len(plan)], strict=True):
        y = perturb_tract(x, tract_factor(rng))
        items.append((np.round(np.clip(y, -1, 1) * 32767).astype(np.int16), label_of(language, text), text))
    letters: dict[str, list[np.ndarray]] = {}
    for (w, _), x in zip(letters_plan, audio[len(plan):], strict=True):
        letters.setdefault(w, []).append(x)
    return items, letters


def build_examples(settings, language, folder, seed: int, takes: int = 3, progress=print):
    """(list of (frames, 96) embeddings, labels, sources, report) for every augmented example."""
    rate = settings.audio.sample_rate_hz
    floor = settings.audio.noise_floor_dbfs
    rng = np.random.default_rng([seed, 41])
    t0 = time.perf_counter()
    real, digits, sources = real_items(folder, language, settings, progress)
    kept, n_digits = [], 0
    for pcm, text, _ in real:
        if text in NUMBER_WORDS:  # lone digits are out of grammar; a few hundred are enough garbage
            n_digits += 1
            if n_digits > 300:
                continue
        kept.append((pcm, label_of(language, text), text))
    synth, letters = synthetic_items(settings, language, rng, 40, 700, 200)
    spliced = [spliced_coordinate(language, letters, digits, rate, rng) for _ in range(500)]
    items = kept + synth + [(p, COORDINATE, t) for p, t in spliced]
    origin = ["real"] * len(kept) + ["synthetic"] * len(synth) + ["spliced"] * len(spliced)
    noises = noise_bank(settings, 30, 6.0, seed)
    clips = [p.astype(np.float32) / 32767.0 for p, _, _ in real]
    noises += [room_noise(clips, rate, 6.0, np.random.default_rng([seed, k])) for k in range(30)]
    progress(f"embedding data: {len(kept)} real, {len(synth)} synthetic, {len(spliced)} spliced "
             f"coordinates, {len(noises)} noise segments ({time.perf_counter() - t0:.0f} s)")
    embed = SpeechEmbedding()
    index = {c: i for i, c in enumerate(classes())}
    feats, labels, kinds = [], [], []
    t1 = time.perf_counter()
    for k, ((pcm, cls, _), where) in enumerate(zip(items, origin, strict=True)):
        for j in range(takes):
            feats.append(embed(_render(pcm, rate, rng, noises, floor, plain=(j == 0 and where == "real"))))
            labels.append(index[cls])
            kinds.append(where)
        if k % 500 == 0:
            progress(f"embeddings: {k}/{len(items)} items ({time.perf_counter() - t1:.0f} s)")
    for _ in range(len(items) * takes // 12):
        feats.append(embed(_noise_take(noises, rate, rng, floor)))
        labels.append(index[NOISE])
        kinds.append("noise")
    counts = {c: int(np.sum(np.asarray(labels) == i)) for c, i in index.items()}
    report = {"real_recordings": len(kept), "synthetic_utterances": len(synth),
              "spliced_coordinates": len(spliced),
              "takes": takes, "examples": len(feats), "per_class": counts, "corpora": sources,
              "data_s": time.perf_counter() - t0}
    return feats, np.asarray(labels), kinds, report


def fit(feats, labels, seed: int, epochs: int = 40, width: int = 128, lr: float = 2e-3, progress=print,
        batch: int = 64):
    """The classifier trained on the embeddings; returns (network, report)."""
    import torch

    torch.manual_seed(seed)
    rng = np.random.default_rng([seed, 43])
    n_cls = len(classes())
    net = build_classifier(n_cls, width=width)
    allf = np.concatenate(feats)
    net.mean.copy_(torch.from_numpy(allf.mean(0)))
    net.std.copy_(torch.from_numpy(allf.std(0) + 1e-3))
    counts = np.bincount(labels, minlength=n_cls).astype(np.float64)
    weight = torch.tensor((counts.sum() / np.maximum(counts, 1)) ** 0.5, dtype=torch.float32)
    loss_fn = torch.nn.CrossEntropyLoss(weight=weight / weight.mean(), label_smoothing=0.05)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=0.01)
    steps = epochs * (len(feats) // batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    net.train()
    losses = []
    t0 = time.perf_counter()
    for step in range(steps):
        idx = rng.integers(0, len(feats), batch)
        seqs = []
        for i in idx:
            f = feats[int(i)]
            if f.shape[0] > 4 and rng.random() < 0.5:  # drop up to 2 edge frames: other endpointing
                a, b = int(rng.integers(0, 3)), int(rng.integers(0, 3))
                f = f[a : f.shape[0] - b]
            seqs.append(f)
        t_max = max(s.shape[0] for s in seqs)
        x = np.zeros((batch, t_max, feats[0].shape[1]), np.float32)
        m = np.zeros((batch, t_max), bool)
        for j, s in enumerate(seqs):
            x[j, : s.shape[0]] = s
            m[j, : s.shape[0]] = True
        logits = net(torch.from_numpy(x), torch.from_numpy(m))
        loss = loss_fn(logits, torch.from_numpy(labels[idx]).long())
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.item()))
        if (step + 1) % 500 == 0 or step + 1 == steps:
            progress(f"embedding classifier step {step + 1}/{steps}: loss {np.mean(losses[-500:]):.3f} "
                     f"({time.perf_counter() - t0:.0f} s)")
    net.eval()
    report = {"epochs": epochs, "steps": steps, "batch": batch, "learning_rate": lr, "width": width,
              "final_loss": float(np.mean(losses[-500:])), "fit_s": time.perf_counter() - t0,
              "parameters": int(sum(p.numel() for p in net.parameters()))}
    return net, report


def _examples(settings, language, folder, seed: int, takes: int, progress, cache):
    """(embeddings, labels, report) of one draw of the augmented examples: read from ``cache`` (an .npz
    path) when it exists, else built (seed ``seed``) and written there."""
    import json
    from pathlib import Path

    if cache is not None and Path(cache).exists():
        z = np.load(cache, allow_pickle=False)
        feats = np.split(z["features"], np.cumsum(z["lengths"])[:-1])
        progress(f"embedding examples read from {cache}: {len(feats)}")
        return feats, z["labels"], json.loads(str(z["report"]))
    feats, labels, _, report = build_examples(settings, language, folder, seed, takes, progress)
    if cache is not None:
        np.savez(cache, features=np.concatenate(feats), lengths=np.asarray([f.shape[0] for f in feats]),
                 labels=labels, report=json.dumps(report))
    return feats, labels, report


def draw_cache(cache, draw: int):
    """The cache file of draw ``draw``: ``cache`` itself for the first, ``STEM_draw1.npz`` ... after."""
    if cache is None or draw == 0:
        return cache
    stem = str(cache)[: -len(".npz")] if str(cache).endswith(".npz") else str(cache)
    return f"{stem}_draw{draw}.npz"


def train_embedding(settings, language, folder, seed: int, takes: int = 3, progress=print, cache=None,
                    members: int = 1, draws: int = 1):
    """Fit ``members`` classifiers (seeds ``seed`` .. ``seed + members - 1``) on each of ``draws`` draws
    of the augmented examples (draw d built with seed ``seed + d``; read from / written to
    :func:`draw_cache` of ``cache``); returns (networks, report).

    Why several: the engine averages their posteriors (:func:`speech.embedding.average_classifier`).
    Classifiers that differ in initialisation, batch order and the augmentation of their examples
    disagree on the utterances near a decision boundary.  On the validation speakers ten averaged
    separated commands from other words better than one; at thresholds re-chosen for them they did not
    do better on held-out speakers, so the shipped file has one (speech/NOTES.md "Ten classifiers
    averaged")."""
    nets, fits, data_reports = [], [], []
    for d in range(draws):
        feats, labels, data_report = _examples(settings, language, folder, seed + d, takes, progress,
                                               draw_cache(cache, d))
        data_reports.append(data_report)
        for k in range(members):
            net, fit_report = fit(feats, labels, seed + k, progress=progress)
            nets.append(net)
            fits.append({"examples_seed": seed + d, "seed": seed + k, **fit_report})
    report = {**data_reports[0], **fits[0], "draws": data_reports, "members": fits}
    report["final_loss"] = float(np.mean([f["final_loss"] for f in fits]))
    report["fit_s"] = float(sum(f["fit_s"] for f in fits))
    return nets, report


def _word_take(pcm, rate, rng):
    """One word, augmented and trimmed, peak 0.5: float32."""
    x = trim(augment(pcm, rate, rng).astype(np.float32) / 32767.0, rate)
    return x / (np.max(np.abs(x)) + 1e-9) * 0.5


def word_examples(settings, language, folder, seed: int, n_sequences: int = 1500, progress=print):
    """(features (n, WORD_CONTEXT * 96), labels, report) for the coordinate word verifier.

    Sequences of three words as an operator says a coordinate (synthetic letters, real train-part or
    synthetic digits, 30-150 ms apart), one word in five replaced by a real distractor word (its label
    ``<other>``), and isolated words; every word's embeddings taken at its known centre."""
    rate = settings.audio.sample_rate_hz
    floor_dbfs = settings.audio.noise_floor_dbfs
    rng = np.random.default_rng([seed, 47])
    t0 = time.perf_counter()
    names = coordinate_words(language)
    index = {w: i for i, w in enumerate(names)}
    real, _, _ = real_items(folder, language, settings, progress)
    real_words = {}
    others = []
    for pcm, text, _ in real:
        if text in index:
            real_words.setdefault(text, []).append(pcm)
        elif text not in CONTROL_WORDS:
            others.append(pcm)
    digit_words = [w for w in names if w in NUMBER_WORDS]
    letter_words = [w for w in names if w in NATO]
    plan = [(w, Voice(str(rng.choice(TUNING_VOICES)), int(rng.integers(110, 241)), int(rng.integers(0, 100))))
            for w in names[:-1] for _ in range(10)]
    synth: dict[str, list[np.ndarray]] = {}
    for (w, _), x in zip(plan, synthesize_many(plan, settings.audio), strict=True):
        synth.setdefault(w, []).append(np.round(np.clip(x, -1, 1) * 32767).astype(np.int16))
    noises = noise_bank(settings, 20, 6.0, seed + 1)
    clips = [p.astype(np.float32) / 32767.0 for p, _, _ in real]
    noises += [room_noise(clips, rate, 6.0, np.random.default_rng([seed, 100 + k])) for k in range(20)]
    embed = SpeechEmbedding()
    feats, labels = [], []
    floor_rms = 10 ** (floor_dbfs / 20)

    def pick(word):
        if word in real_words and (word in digit_words) and rng.random() < 0.6:
            pool = real_words[word]
        else:
            pool = synth[word]
        return pool[int(rng.integers(len(pool)))]

    t1 = time.perf_counter()
    for k in range(n_sequences):
        alone = rng.random() < 0.25
        words = ([str(rng.choice(names[:-1]))] if alone else
                 [str(rng.choice(letter_words)), str(rng.choice(letter_words)), str(rng.choice(digit_words))])
        pieces, spans, pos = [], [], 0
        for j, w in enumerate(words):
            if j:
                gap = int(rng.uniform(0.03, 0.15) * rate)
                pieces.append((rng.standard_normal(gap) * floor_rms).astype(np.float32))
                pos += gap
            is_other = rng.random() < 0.2 and others
            x = _word_take(others[int(rng.integers(len(others)))] if is_other else pick(w), rate, rng)
            pieces.append(x)
            spans.append((pos, pos + x.size, OTHER if is_other else w))
            pos += x.size
        y = np.concatenate(pieces) * 10 ** (rng.uniform(-24.0, 0.0) / 20)
        lead = int(rng.uniform(0.15, 0.45) * rate)
        y = place(y.astype(np.float32), rate, lead / rate, float(rng.uniform(0.15, 0.45)), floor_dbfs)
        if rng.random() < 0.75:
            noise = noises[int(rng.integers(len(noises)))]
            off = int(rng.integers(0, max(1, noise.size - y.size)))
            snr = float(rng.uniform(0.0, 30.0))
            y = mix_at_snr(y, np.resize(noise[off : off + y.size], y.size), snr, rate)
        emb = embed(np.clip(y, -1, 1).astype(np.float32))
        for a, b, w in spans:
            centre = (lead + (a + b) / 2.0) / 160.0
            centre += float(rng.uniform(-4, 4))  # the decoder's segment edges are not exact
            feats.append(word_window(emb, centre))
            labels.append(index[w])
        if k % 500 == 0:
            progress(f"word examples: {k}/{n_sequences} sequences ({time.perf_counter() - t1:.0f} s)")
    report = {"word_sequences": n_sequences, "word_examples": len(feats), "word_classes": names,
              "word_data_s": time.perf_counter() - t0}
    return np.stack(feats).astype(np.float32), np.asarray(labels), report


def fit_words(feats, labels, n_classes: int, seed: int, epochs: int = 60, width: int = 128, lr: float = 2e-3,
              progress=print):
    """The coordinate word verifier trained on the word examples; returns (network, report)."""
    import torch

    torch.manual_seed(seed)
    rng = np.random.default_rng([seed, 53])
    net = build_word_classifier(n_classes, width=width)
    net.mean.copy_(torch.from_numpy(feats.mean(0)))
    net.std.copy_(torch.from_numpy(feats.std(0) + 1e-3))
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=0.01)
    batch = 128
    steps = epochs * max(1, len(feats) // batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    loss_fn = torch.nn.CrossEntropyLoss(label_smoothing=0.05)
    x_all, y_all = torch.from_numpy(feats), torch.from_numpy(labels).long()
    net.train()
    losses = []
    t0 = time.perf_counter()
    for step in range(steps):
        idx = torch.from_numpy(rng.integers(0, len(feats), batch))
        loss = loss_fn(net(x_all[idx]), y_all[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.item()))
        if (step + 1) % 1000 == 0 or step + 1 == steps:
            progress(f"word verifier step {step + 1}/{steps}: loss {np.mean(losses[-500:]):.3f}")
    net.eval()
    return net, {"word_epochs": epochs, "word_steps": steps, "word_final_loss": float(np.mean(losses[-500:])),
                 "word_parameters": int(sum(p.numel() for p in net.parameters())),
                 "word_fit_s": time.perf_counter() - t0}


def train_words(settings, language, folder, seed: int, progress=print, cache=None):
    """The word verifier: (network, classes, report); examples from ``cache`` (.npz) when it exists."""
    from pathlib import Path

    names = coordinate_words(language)
    if cache is not None and Path(cache).exists():
        import json

        z = np.load(cache, allow_pickle=False)
        feats, labels, report = z["features"], z["labels"], json.loads(str(z["report"]))
        progress(f"word examples read from {cache}: {len(feats)}")
    else:
        feats, labels, report = word_examples(settings, language, folder, seed, progress=progress)
        if cache is not None:
            import json

            np.savez(cache, features=feats, labels=labels, report=json.dumps(report))
    net, fit_report = fit_words(feats, labels, len(names), seed, progress=progress)
    return net, names, {**report, **fit_report}
