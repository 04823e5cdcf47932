"""Training data and training of the paper's BP networks, our enhancer and the word verifier.

`rtctl train-denoiser` (rtctl/cli/train.py) runs these steps and writes the weights.

Data: espeak-ng commands and out-of-grammar phrases spoken by the tuning
voices (never the benchmark's held-out voices), mixed with synthetic robot
noise (servo whine that starts and stops, gear tones, fan, clicks, babble)
at -5..20 dB with leading noise.  Everything derives from ``--seed``; the
same seed, code and espeak-ng version give the same weights (torch runs
single-threaded with deterministic algorithms).
"""

from __future__ import annotations

import logging

from speech import enhancer as enh
from speech.audio import noise_floor
from speech.bp_network import BPNetwork, local_snr_features
from speech.recognizer import GrammarRecognizer
from speech.training import corpus
from speech.training.synthesis import TUNING_VOICES, random_voice
from speech.verifier import GARBAGE, Verifier, build_network, log_mel, patch

log = logging.getLogger(__name__)
STEPS = (
    "bp", "fusion", "enhancer", "verifier", "recognizer", "recognizer_wide", "recognizer_real", "embedding",
    "coordinate_reader",
)
# recognizer_real, embedding and coordinate_reader need real recordings (--real-data): only when asked for
DEFAULT_STEPS = STEPS[:-3]


def wide_settings(settings):
    """Speech settings for the second ensemble member: [speech.training.wide_recognizer] in place of
    the recognizer_* values (``--config B.toml`` with those values trains the same network)."""
    t = settings.training
    w = t.wide_recognizer
    wide = settings.model_copy(deep=True)
    wide.training = t.model_copy(
        update={
            "recognizer_utterances": w.utterances,
            "recognizer_steps": w.steps,
            "recognizer_hidden": w.hidden,
            "recognizer_channels": w.channels,
            "recognizer_espeak_variants": w.espeak_variants,
            "recognizer_snr_min_db": w.snr_min_db,
            "recognizer_snr_max_db": w.snr_max_db,
            "recognizer_emphasis_words": list(w.emphasis_words),
            "recognizer_emphasis_fraction": w.emphasis_fraction,
        }
    )
    return wide


def build_clips(settings, language, n: int, seed: int, snrs=(-5.0, 0.0, 5.0, 10.0, 20.0, 30.0)):
    """``n`` noisy/clean training clips from the tuning voices (2/3 commands, 1/3 out-of-grammar)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    bank = corpus.babble_bank(settings.audio, TUNING_VOICES, rng)
    commands = corpus.sample_commands(language, n, rng)
    clips = []
    for k in range(n):
        if k % 3 == 2:
            phrase = corpus.OUT_OF_GRAMMAR + corpus.PARTIAL_COMMANDS
            text, command = phrase[int(rng.integers(len(phrase)))], None
        else:
            command = commands[k]
            text = language.spoken(command)
        voice = random_voice(rng, TUNING_VOICES)
        clips.append(
            corpus.make_clip(
                text,
                command,
                voice,
                snrs[k % len(snrs)],
                seed * 100_000 + k,
                settings.audio,
                bank,
                lead_s=float(rng.uniform(0.3, 0.7)),
            )
        )
    return clips


def bp_dataset(clips, ss, fusion: bool, max_samples: int, rng):
    import numpy as np

    feats, targets = [], []
    for c in clips:
        sp = ss.spectra(c.noisy)
        s_pow = np.abs(ss.stft(c.clean.astype(np.float64))) ** 2
        power = sp.clean_power if fusion else np.abs(sp.noisy) ** 2
        # cells spectral subtraction zeroed carry no information (any gain gives 0): leave them out
        keep = (power > 1e-10).reshape(-1)
        feats.append(local_snr_features(power, sp.noise_power)[keep])
        targets.append(np.clip(np.sqrt(s_pow / (power + 1e-12)), 0.0, 1.0).reshape(-1)[keep])
    x, y = np.concatenate(feats), np.concatenate(targets).astype(np.float32)
    idx = rng.choice(x.shape[0], size=min(max_samples, x.shape[0]), replace=False)
    return x[idx], y[idx]


def train_bp(x, y, t, seed: int):
    """The paper's training: SGD with momentum, MSE, stop at the error goal or max epochs."""
    import numpy as np
    import torch

    torch.manual_seed(seed)
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], t.hidden_neurons),
        torch.nn.Tanh(),
        torch.nn.Linear(t.hidden_neurons, 1),
        torch.nn.Sigmoid(),
    )
    opt = torch.optim.SGD(net.parameters(), lr=t.learning_rate, momentum=t.momentum)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y).unsqueeze(1)
    gen = torch.Generator().manual_seed(seed)
    mse, epoch = float("nan"), 0
    for epoch in range(1, t.max_epochs + 1):
        perm = torch.randperm(xt.shape[0], generator=gen)
        total = 0.0
        for i in range(0, xt.shape[0], t.batch_size):
            b = perm[i : i + t.batch_size]
            opt.zero_grad()
            loss = torch.nn.functional.mse_loss(net(xt[b]), yt[b])
            loss.backward()
            opt.step()
            total += loss.item() * b.numel()
        mse = total / xt.shape[0]
        if epoch % 50 == 0:
            log.info("BP epoch %d: MSE %.5f", epoch, mse)
        if mse <= t.error_goal:
            break
    w1, b1 = net[0].weight.detach().numpy().T, net[0].bias.detach().numpy()
    w2, b2 = net[2].weight.detach().numpy().T, net[2].bias.detach().numpy()
    return BPNetwork(w1, b1, w2, b2), {
        "epochs": epoch,
        "final_mse": mse,
        "samples": int(x.shape[0]),
        "goal_reached": bool(mse <= t.error_goal),
        "mse_check": float(np.mean((BPNetwork(w1, b1, w2, b2).gain(x) - y) ** 2)),
    }


def train_enhancer(clips, ss, epochs: int, seed: int):
    """Adam on the mask MSE (target: ideal ratio mask, floored like the inference gain)."""
    import numpy as np
    import torch

    bands = enh.band_matrix(ss.n_bins, ss.rate_hz)
    xs, ys = [], []
    for c in clips:
        sp = ss.spectra(c.noisy)
        xs.append(enh.frame_features(sp, bands))
        s_mag = np.abs(ss.stft(c.clean.astype(np.float64)))
        ys.append(np.clip(s_mag / (np.abs(sp.noisy) + 1e-9), enh.GAIN_FLOOR, 1.0).astype(np.float32))
    x, y = torch.from_numpy(np.concatenate(xs)), torch.from_numpy(np.concatenate(ys))
    torch.manual_seed(seed)
    hidden = 128
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], hidden),
        torch.nn.ReLU(),
        torch.nn.Linear(hidden, hidden),
        torch.nn.ReLU(),
        torch.nn.Linear(hidden, ss.n_bins),
    )
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(seed)
    floor = enh.GAIN_FLOOR
    mse = float("nan")
    for epoch in range(1, epochs + 1):
        perm = torch.randperm(x.shape[0], generator=gen)
        total = 0.0
        for i in range(0, x.shape[0], 128):
            b = perm[i : i + 128]
            opt.zero_grad()
            pred = floor + (1 - floor) * torch.sigmoid(net(x[b]))
            loss = torch.nn.functional.mse_loss(pred, y[b])
            loss.backward()
            opt.step()
            total += loss.item() * b.numel()
        mse = total / x.shape[0]
        if epoch % 10 == 0:
            log.info("enhancer epoch %d: MSE %.5f", epoch, mse)
    layers = [
        (m.weight.detach().numpy().T.copy(), m.bias.detach().numpy().copy())
        for m in net
        if isinstance(m, torch.nn.Linear)
    ]
    return enh.Enhancer(layers, ss), {
        "epochs": epochs,
        "final_mse": mse,
        "frames": int(x.shape[0]),
        "parameters": int(sum(p.numel() for p in net.parameters())),
    }


def _verifier_patches(clips, language, settings, rng):
    """Word patches and labels: aligned true words (jittered), and what the decoder hypothesised."""
    import numpy as np

    rec = GrammarRecognizer(language, settings.recognizer, settings.audio.sample_rate_hz, verify=False)
    xs, durs, labels = [], [], []

    def add(mel, w, s, e):
        xs.append(patch(mel, s, e))
        durs.append(np.log(max(1, e - s + 1)))
        labels.append(w)

    for c in clips:
        mel = log_mel(c.noisy)
        truth = []
        if c.command is not None:
            clean = c.clean + noise_floor(c.clean.size, settings.audio)
            truth = rec.align(clean, language.spoken(c.command))
            for w, s, e in truth:
                add(mel, w, s, e)
                for _ in range(2):
                    j = rng.integers(-2, 3, size=2)
                    add(mel, w, max(0, s + int(j[0])), max(s + 1, e + int(j[1])))
        _, hyp, _ = rec.decode(c.noisy)
        for _, s, e in hyp:
            label = GARBAGE
            for tw, ts, te in truth:  # the word really spoken under most of this segment
                if min(e, te) - max(s, ts) > 0.5 * (e - s + 1):
                    label = tw
            add(mel, label, s, e)
    return np.stack(xs), np.asarray(durs, np.float32), labels


def train_verifier(clips, language, settings, epochs: int, seed: int):
    """Cross-entropy training of the word verifier CNN (AdamW, one-cycle schedule); 15 % held out."""
    import numpy as np
    import torch

    rng = np.random.default_rng(seed)
    x, dur, labels = _verifier_patches(clips, language, settings, rng)
    classes = sorted(language.vocabulary()) + [GARBAGE]
    index = {w: i for i, w in enumerate(classes)}
    y = np.asarray([index[w] for w in labels])
    order = rng.permutation(len(y))
    n_val = max(1, int(0.15 * len(y)))
    val, tr = order[:n_val], order[n_val:]
    torch.manual_seed(seed)
    net = build_network(len(classes))
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=3e-3, total_steps=epochs * ((len(tr) + 63) // 64))
    xt, dt, yt = torch.from_numpy(x), torch.from_numpy(dur), torch.from_numpy(y)
    gen = torch.Generator().manual_seed(seed)
    tr_t = torch.from_numpy(tr)
    for epoch in range(1, epochs + 1):
        net.train()
        perm = tr_t[torch.randperm(tr_t.numel(), generator=gen)]
        for i in range(0, perm.numel(), 64):
            b = perm[i : i + 64]
            opt.zero_grad()
            loss = torch.nn.functional.cross_entropy(net(xt[b], dt[b]), yt[b])
            loss.backward()
            opt.step()
            sched.step()
        log.info("verifier epoch %d: loss %.4f", epoch, loss.item())
    net.eval()
    with torch.no_grad():
        pred = net(xt[val], dt[val]).argmax(dim=1).numpy()
    return Verifier(net, classes), {
        "patches": int(len(y)),
        "garbage_patches": int(np.sum(y == index[GARBAGE])),
        "val_accuracy": float(np.mean(pred == y[val])),
        "epochs": epochs,
        "parameters": int(sum(p.numel() for p in net.parameters())),
        "utterances": len(clips),
    }
