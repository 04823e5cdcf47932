"""`rtctl bench decode`: the neural recognizer's decode time, and its phrase scoring by the CTC trie
against the batched ctc_loss baseline, in the same process.

For utterances of 1-4 s (noise-mixed espeak-ng commands when espeak-ng is installed, else noise),
per network of the shipped ensemble: the time to score every phrase of the grammar with
``PhraseTrie.log_likelihoods`` and with one batched ``ctc_loss`` call, their ratio and largest
difference; then the whole ``NeuralDecoder.score`` (features, every network, fusion) with the
networks on ``decode_threads`` against the same networks one after another.  Each torch kernel runs
on one thread (``torch.set_num_threads(1)``), as in `rtctl bench speech`.
"""

from __future__ import annotations

import argparse
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeats", type=int, default=40, help="timed runs per utterance length")
    parser.add_argument("--config", default=None, help="TOML override file")


def _utterances(settings, rng):
    """(seconds, float32 audio) for 1, 2, 3, 4 s: a spoken command padded with robot noise at 5 dB."""
    import numpy as np

    from speech.training.robot_noise import mix_at_snr, robot_noise
    from speech.training.synthesis import Voice, espeak_available, synthesize

    rate = settings.audio.sample_rate_hz
    out = []
    for seconds in (1.0, 2.0, 3.0, 4.0):
        n = int(seconds * rate)
        clean = np.zeros(n, np.float32)
        if espeak_available():
            x = synthesize("echo foxtrot three", Voice("en-us", 170, 50), settings.audio)[: n - rate // 5]
            clean[rate // 10 : rate // 10 + x.size] = x
        noise = robot_noise(n, rate, rng).astype(np.float32)
        mixed = mix_at_snr(clean, noise, 5.0, rate).astype(np.float32) if clean.any() else noise
        out.append((seconds, mixed))
    return out


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from rtctl.bench.report import print_table, summarize, write_json
    from rtctl.config import load_config
    from rtctl.protocol.language import CommandLanguage
    from speech.neural import NeuralDecoder, NeuralRecognizer

    if args.repeats < 1:
        print("rtctl bench decode: --repeats must be at least 1")
        return 2
    torch.set_num_threads(1)
    config = load_config(args.config)
    try:
        decoder = NeuralRecognizer(CommandLanguage.from_config(config), config.speech.recognizer).decoder
    except ValueError as exc:  # missing, corrupt or mismatched weights
        print(f"rtctl bench decode: {exc}")
        return 2
    seqs = [[decoder.index[w] for w in p.split()] for p, _ in decoder.phrases] + [
        [decoder.index[w] for w in p.split()] for p in decoder.partials
    ]
    lengths = torch.tensor([len(s) for s in seqs])
    targets = torch.tensor([s + [0] * (int(lengths.max()) - len(s)) for s in seqs])

    def timed(fn, repeats):
        samples = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            samples.append((time.perf_counter() - t0) * 1000.0)
        return summarize(samples)

    utterances = _utterances(config.speech, np.random.default_rng(11))
    rows, records = [], []
    for seconds, audio in utterances:
        lps = decoder.member_log_probs(audio)
        for k, lp in enumerate(lps):
            ref = decoder._ctc_scores(lp, targets, lengths).double().numpy()
            got = decoder._trie.log_likelihoods(lp)
            finite = np.isfinite(got)
            err = float(np.abs(got[finite] - ref[finite]).max()) if finite.any() else float("nan")
            base = timed(lambda lp=lp: decoder._ctc_scores(lp, targets, lengths), args.repeats)
            trie = timed(lambda lp=lp: decoder._trie.log_likelihoods(lp), args.repeats)
            rec = {
                "seconds": seconds, "network": k, "frames": int(lp.shape[0]), "phrases": len(seqs),
                "ctc_loss_ms": base, "trie_ms": trie, "ratio_p50": base["p50"] / trie["p50"],
                "max_abs_diff_nats": err, "underflowed": int((~finite).sum()),
            }
            records.append(rec)
            rows.append([seconds, k, rec["frames"], base["p50"], base["p99"], trie["p50"], trie["p99"],
                         rec["ratio_p50"], err, rec["underflowed"]])
    print_table(
        f"phrase scoring per network ({len(seqs)} phrases; ctc_loss = baseline, same process, 1 thread)",
        ["utterance s", "network", "frames", "ctc_loss p50 ms", "ctc_loss p99 ms", "trie p50 ms",
         "trie p99 ms", "ratio p50", "max |diff| nats", "underflowed"],
        rows,
    )
    # the whole decode on the configured decode_threads against the same networks one after another
    # (the baseline), interleaved run by run so both see the same machine load
    threads = decoder.decode_threads
    serial = NeuralDecoder(
        decoder.network, decoder.classes, decoder.language, decoder.rate_hz, bool(decoder.partials),
        tuple(decoder.networks[1:]), decoder.frame_phases, decode_threads=1,
    )
    whole = []
    for seconds, audio in utterances:
        base, got = [], []
        for _ in range(args.repeats):
            for dec, out in ((serial, base), (decoder, got)):
                t0 = time.perf_counter()
                dec.score(audio)
                out.append((time.perf_counter() - t0) * 1000.0)
        b, s = summarize(base), summarize(got)
        whole.append(
            {"seconds": seconds, "score_ms": s, "one_thread_ms": b, "ratio_p50": b["p50"] / s["p50"]}
        )
    print_table(
        f"NeuralDecoder.score, {len(decoder.networks)} networks (features + networks + trie + fusion) on "
        f"decode_threads = {threads}, against one thread (baseline, same process, interleaved)",
        ["utterance s", "p50 ms", "p99 ms", "1 thread p50 ms", "1 thread p99 ms", "speed-up p50"],
        [[w["seconds"], w["score_ms"]["p50"], w["score_ms"]["p99"], w["one_thread_ms"]["p50"],
          w["one_thread_ms"]["p99"], w["ratio_p50"]] for w in whole],
    )
    write_json(args.json, {"benchmark": "decode", "phrase_scoring": records, "score": whole,
                           "networks": len(decoder.networks), "decode_threads": threads,
                           "repeats": args.repeats})
    return 0
