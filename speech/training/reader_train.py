"""Training recipe of the coordinate reader (speech/coordinate_reader.py).

Examples: coordinates as an operator says them, "letter letter depth".  Three in four are spliced from
single words 20-200 ms apart: letters from espeak-ng's tuning voices (no real recording of the letters
is in the training data: the one real letter voice is what the benchmark measures), depths 60 % real
train-part speakers, 40 % espeak-ng; one in four is a whole phrase spoken by espeak-ng (connected
speech).  Each is augmented (speed, pitch, EQ, reverberation: ``real_train.augment`` per word), placed at
-24..0 dB with 50-500 ms of floor around it, mixed with robot or real-room noise at 0-30 dB four times in
five, padded to 2 s as the engine pads (``centre_in_floor``), and turned into its embedding sequence.
The reader is then fitted with CTC on those sequences.
"""

from __future__ import annotations

import time

import numpy as np

from rtctl.protocol.language import NATO, NUMBER_WORDS
from speech.coordinate_reader import build_reader
from speech.embedding import SpeechEmbedding, centre_in_floor, coordinate_words
from speech.training.embedding_train import _word_take
from speech.training.neural_train import noise_bank
from speech.training.real_corpus import place, room_noise, trim
from speech.training.real_train import real_items
from speech.training.robot_noise import mix_at_snr
from speech.training.synthesis import TUNING_VOICES, Voice, synthesize_many

PADDED_S = 2.0  # as [speech.recognizer.embedding] min_utterance_s pads what the reader reads


def _voice(rng) -> Voice:
    return Voice(str(rng.choice(TUNING_VOICES)), int(rng.integers(100, 251)), int(rng.integers(0, 100)))


def reader_examples(settings, language, folder, seed: int, n_sequences: int, progress=print):
    """(embeddings (n, steps, 96) zero-padded, lengths (n,), labels (n, 3) word indices, words, report)."""
    rate = settings.audio.sample_rate_hz
    floor_dbfs = settings.audio.noise_floor_dbfs
    rng = np.random.default_rng([seed, 71])
    t0 = time.perf_counter()
    words = coordinate_words(language)[:-1]  # the verifier's classes without <other>
    index = {w: i for i, w in enumerate(words)}
    letters = [w for w in words if w in NATO]
    depths = [w for w in words if w in NUMBER_WORDS]
    real, _, _ = real_items(folder, language, settings, progress)
    real_depths: dict[str, list[np.ndarray]] = {}
    for pcm, text, _ in real:
        if text in depths:
            real_depths.setdefault(text, []).append(pcm)
    plan = [(w, _voice(rng)) for w in words for _ in range(20)]
    synth: dict[str, list[np.ndarray]] = {}
    for (w, _), x in zip(plan, synthesize_many(plan, settings.audio), strict=True):
        synth.setdefault(w, []).append(np.round(np.clip(x, -1, 1) * 32767).astype(np.int16))

    def draw() -> list[str]:
        return [str(rng.choice(letters)), str(rng.choice(letters)), str(rng.choice(depths))]

    n_phrases = n_sequences // 4
    phrase_words = [draw() for _ in range(n_phrases)]
    phrases = synthesize_many([(" ".join(ws), _voice(rng)) for ws in phrase_words], settings.audio)
    noises = noise_bank(settings, 20, 6.0, seed + 1)
    clips = [p.astype(np.float32) / 32767.0 for p, _, _ in real]
    noises += [room_noise(clips, rate, 6.0, np.random.default_rng([seed, 100 + k])) for k in range(20)]
    floor_rms = 10 ** (floor_dbfs / 20)

    def pick(w: str) -> np.ndarray:
        pool = real_depths[w] if w in real_depths and rng.random() < 0.6 else synth[w]
        return pool[int(rng.integers(len(pool)))]

    embed = SpeechEmbedding()
    seqs, labels = [], []
    t1 = time.perf_counter()
    for k in range(n_sequences):
        if k < n_phrases:
            y = np.asarray(phrases[k], np.float32)
            y = trim(y / (np.max(np.abs(y)) + 1e-9) * 0.5, rate)
            ws = phrase_words[k]
        else:
            ws = draw()
            pieces = []
            for j, w in enumerate(ws):
                if j:
                    gap = int(rng.uniform(0.02, 0.2) * rate)
                    pieces.append((rng.standard_normal(gap) * floor_rms).astype(np.float32))
                pieces.append(_word_take(pick(w), rate, rng))
            y = np.concatenate(pieces)
        y = (y * 10 ** (rng.uniform(-24.0, 0.0) / 20)).astype(np.float32)
        y = place(y, rate, float(rng.uniform(0.05, 0.5)), float(rng.uniform(0.05, 0.5)), floor_dbfs)
        if rng.random() < 0.8:
            noise = noises[int(rng.integers(len(noises)))]
            off = int(rng.integers(0, max(1, noise.size - y.size)))
            y = mix_at_snr(
                y, np.resize(noise[off : off + y.size], y.size), float(rng.uniform(0.0, 30.0)), rate
            )
        y = centre_in_floor(np.clip(y, -1, 1).astype(np.float32), int(PADDED_S * rate))
        seqs.append(embed(y).astype(np.float32))
        labels.append([index[w] for w in ws])
        if k % 1000 == 0:
            progress(f"reader examples: {k}/{n_sequences} ({time.perf_counter() - t1:.0f} s)")
    lengths = np.array([e.shape[0] for e in seqs])
    x = np.zeros((len(seqs), int(lengths.max()), seqs[0].shape[1]), np.float32)
    for i, e in enumerate(seqs):
        x[i, : e.shape[0]] = e
    report = {
        "reader_sequences": n_sequences,
        "reader_phrases": n_phrases,
        "reader_words": words,
        "reader_data_s": time.perf_counter() - t0,
    }
    return x, lengths, np.asarray(labels), words, report


def fit_reader(
    x,
    lengths,
    labels,
    n_words: int,
    seed: int,
    epochs: int = 25,
    batch: int = 64,
    lr: float = 2e-3,
    progress=print,
):
    """One reader network fitted with CTC on the examples; returns (network, report)."""
    import torch

    torch.manual_seed(seed)
    rng = np.random.default_rng([seed, 73])
    net = build_reader(n_words)
    frames = np.concatenate([x[i, : lengths[i]] for i in range(len(x))])
    net.mean.copy_(torch.from_numpy(frames.mean(0)))
    net.std.copy_(torch.from_numpy(frames.std(0) + 1e-3))
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=0.01)
    steps = max(1, epochs * (len(x) // batch))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    ctc = torch.nn.CTCLoss(blank=0, zero_infinity=True)
    xt, lt = torch.from_numpy(x), torch.from_numpy(lengths).long()
    yt = torch.from_numpy(labels + 1).long()  # output 0 is the blank
    target_len = torch.full((batch,), labels.shape[1], dtype=torch.long)
    net.train()
    losses = []
    t0 = time.perf_counter()
    for step in range(steps):
        idx = torch.from_numpy(rng.integers(0, len(x), batch))
        loss = ctc(net(xt[idx]).transpose(0, 1), yt[idx], lt[idx], target_len)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
        opt.step()
        sched.step()
        losses.append(float(loss.item()))
        if (step + 1) % 500 == 0 or step + 1 == steps:
            progress(f"coordinate reader step {step + 1}/{steps}: CTC loss {np.mean(losses[-500:]):.3f}")
    net.eval()
    return net, {
        "reader_epochs": epochs,
        "reader_steps": steps,
        "reader_final_loss": float(np.mean(losses[-500:])),
        "reader_parameters": int(sum(p.numel() for p in net.parameters())),
        "reader_fit_s": time.perf_counter() - t0,
    }


def train_reader(
    settings,
    language,
    folder,
    seed: int,
    n_sequences: int,
    members: int = 1,
    epochs: int = 25,
    progress=print,
    cache=None,
):
    """(networks, words, report): ``members`` readers (seeds seed, seed + 1, ...) on one set of examples,
    read from ``cache`` (.npz) when it exists, else built and written there."""
    import json
    from pathlib import Path

    if cache is not None and Path(cache).exists():
        z = np.load(cache, allow_pickle=False)
        x, lengths, labels = z["x"], z["lengths"], z["labels"]
        words, report = [str(w) for w in z["words"]], json.loads(str(z["report"]))
        progress(f"reader examples read from {cache}: {len(x)}")
    else:
        x, lengths, labels, words, report = reader_examples(
            settings, language, folder, seed, n_sequences, progress
        )
        if cache is not None:
            np.savez(
                cache, x=x, lengths=lengths, labels=labels, words=np.array(words), report=json.dumps(report)
            )
    nets, fits = [], []
    for m in range(members):
        net, fit = fit_reader(x, lengths, labels, len(words), seed + m, epochs=epochs, progress=progress)
        nets.append(net)
        fits.append(fit)
    report.update({k: v for k, v in fits[0].items() if k != "reader_fit_s"})
    report["reader_members"] = members
    report["reader_fit_s"] = float(sum(f["reader_fit_s"] for f in fits))
    return nets, words, report
