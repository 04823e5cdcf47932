"""`rtctl bench speech` (alias `voice`): command recognition across SNRs, engines and front ends, held-out.

Clips: espeak-ng commands (half targets, half control words), out-of-grammar
speech (theatre talk and partial commands such as "india alpha") and noise
only, spoken by the held-out voices (never used for training or tuning) with
random speed and pitch, mixed with held-out robot-noise seeds at each SNR
after 0.5 s of leading noise.  ``--tuning`` uses the tuning voices and seeds
instead, ``--validation`` espeak-ng voices that are in neither set and never
trained on (with tuning seeds): both are for choosing, never the held-out run.  The same clean
utterances are used at every SNR and for every front end (paired comparison).  Each clip is one
utterance, decoded like `rtctl recognize` does.

Reported per SNR and front end: exact-command accuracy, false-command rate
(with 95 % Wilson intervals: 600 clips pin a 1 % rate only to about 0.5-2 %; and
the share of false commands that were a "stop", the safe direction the
asymmetric policy accepts) and rejection rate (in-grammar clips), out-of-grammar false-accept rate
(out-of-grammar speech and noise), stop recall; per front end: end of
speech -> command latency (hangover + denoise + decode, p50/p95), decode
latency p50/p99, denoiser real-time factor, SNR after denoising, and the
paper's figures beside ours.  Figures are wall-clock on this machine.
"""

from __future__ import annotations

import argparse
import time

PAPER = {
    "accuracy_raw_pct": [75.0, 82.5],
    "accuracy_fusion_pct": [87.5, 95.0],
    "delay_s": {"spectral": 0.814, "bp": 2.368, "fusion": 1.314},
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--commands", type=int, default=80, help="in-grammar clips per SNR (default 80)")
    parser.add_argument(
        "--oog", type=int, default=40, help="out-of-grammar / noise-only clips per SNR (default 40)"
    )
    parser.add_argument(
        "--full", action="store_true", help="full run: 200 commands and 80 out-of-grammar per SNR"
    )
    parser.add_argument(
        "--snrs",
        help="comma-separated SNRs in dB (default 20,10,5,0,-5; with --real: clean, or e.g. clean,10)",
    )
    parser.add_argument(
        "--front-ends",
        help="comma-separated; every engine runs on the first, the first engine on the others "
        "(default raw,spectral,bp,fusion,enhancer; with --real: raw)",
    )
    parser.add_argument(
        "--engines", help="comma-separated recognition engines (default: the configured engine, then "
        "neural, pocketsphinx and both; with --real: the configured engine and neural)"
    )
    real = parser.add_argument_group("real recordings (rtctl/bench/voice_real.py)")
    real.add_argument(
        "--real", metavar="DIR", help="a folder with manifest.csv (path,transcript,speaker,...)"
    )
    real.add_argument(
        "--part", default="all", choices=("all", "train", "validation", "test"),
        help="speakers of this part of the speaker split (default all: a user's own folder)",
    )
    real.add_argument("--coordinates", type=int, default=100, help="spliced coordinates (default 100)")
    real.add_argument("--lone-digits", type=int, default=40, help="lone digits, out of grammar (default 40)")
    real.add_argument("--noise-trials", type=int, default=40, help="noise-only trials (default 40)")
    real.add_argument("--max-per-word", type=int, default=0, help="at most this many clips a word (0 = all)")
    real.add_argument(
        "--max-per-speaker-word", type=int, default=0,
        help="at most this many clips of one word by one speaker (0 = all)",
    )
    real.add_argument(
        "--listen", action="store_true",
        help="decode each trial through the speech node as `rtctl listen` does (endpointer, pieces joined), "
        "end of speech taken from the endpointer",
    )
    real.add_argument(
        "--noise", choices=("room", "robot"), default="room",
        help="what is mixed in at an SNR: the recordings' own non-speech stretches, or synthetic robot noise",
    )
    parser.add_argument(
        "--tuning", action="store_true", help="use the tuning voices and seeds (for tuning only)"
    )
    parser.add_argument(
        "--validation",
        action="store_true",
        help="espeak-ng voices never trained on nor held out, tuning seeds (to choose between models)",
    )
    parser.add_argument("--seed", type=int, default=2026, help="which held-out clips (default 2026)")
    parser.add_argument("--config", help="TOML override file")


def _snr_db(ref, est) -> float:
    import numpy as np

    err = np.sum((ref.astype(np.float64) - est) ** 2)
    return float(10 * np.log10(np.sum(ref.astype(np.float64) ** 2) / max(err, 1e-20)))


def _parsed(language, text: str) -> str | None:
    """Canonical form of a hypothesis before the confidence decision (None if it does not parse)."""
    try:
        return language.parse(text).canonical if text else None
    except ValueError:
        return None


def _endpointed(clips, n_cmd, pipe, s, rate) -> dict:
    """The `rtctl listen` path: the speech node itself (endpointer -> pipeline per
    piece, pieces joined after a rejection) in 20 ms blocks, publishing into a list.

    ``covered``: some utterance spans the speech (from <= 50 ms after its start to >= 100 ms before
    its end); ``exact`` / ``false``: the commands published over the whole clip are exactly [truth] /
    contain a wrong one; ``joined``: clips whose right command came from a joined decode; ``oog``:
    out-of-grammar and noise clips with any command published.
    """
    import numpy as np

    from speech.endpointing import utterances
    from speech.node import SpeechNode

    covered = exact = false = joined = 0
    e2e_ms: list[float] = []
    for clip in clips[:n_cmd]:
        k = rate // 100  # 10 ms frames above -40 dBFS (the synthesised speech, not its -50 dBFS floor)
        frames = clip.clean[: clip.clean.size // k * k].reshape(-1, k)
        nz = np.sqrt(np.mean(frames.astype(np.float64) ** 2, axis=1)) > 0.01
        t0, t1 = nz.argmax() * 0.01, (nz.size - nz[::-1].argmax()) * 0.01
        blocks = [clip.noisy[i : i + 320] for i in range(0, clip.noisy.size, 320)]
        us = list(utterances(blocks, s.endpoint, rate))
        covered += int(any(u.start_s <= t0 + 0.05 and u.speech_end_s >= t1 - 0.1 for u in us))
        if pipe is not None:
            done = [p for p in SpeechNode(pipe, lambda _msg: None, first_seq=0).feed(blocks) if p.message]
            got = [p.result.recognition.command for p in done]
            e2e_ms += [p.end_of_speech_to_publish_ms for p in done]
            exact += int(got == [clip.command])
            false += int(any(c != clip.command for c in got))
            joined += int(got == [clip.command] and done[0].joined)
    oog = 0
    for clip in clips[n_cmd:] if pipe is not None else []:
        blocks = [clip.noisy[i : i + 320] for i in range(0, clip.noisy.size, 320)]
        oog += int(any(p.message for p in SpeechNode(pipe, lambda _msg: None, first_seq=0).feed(blocks)))
    n = max(1, n_cmd)
    return {
        "covered_pct": 100.0 * covered / n,
        "exact_pct": 100.0 * exact / n if pipe else float("nan"),
        "false_pct": 100.0 * false / n if pipe else float("nan"),
        "joined_pct": 100.0 * joined / n if pipe else float("nan"),
        "oog_pct": 100.0 * oog / max(1, len(clips) - n_cmd) if pipe else float("nan"),
        "e2e_p50_ms": float(np.percentile(e2e_ms, 50)) if e2e_ms else float("nan"),
        "e2e_p95_ms": float(np.percentile(e2e_ms, 95)) if e2e_ms else float("nan"),
    }


def systems(engines: list[str], front_ends: list[str]) -> list[tuple[str, str]]:
    """(engine, front end) pairs: every engine on the first front end, the first engine on the others."""
    return [(e, front_ends[0]) for e in engines] + [(engines[0], f) for f in front_ends[1:]]


def _score(clips, pipe, n_cmd: int, n_oog: int, language) -> tuple[dict, list[dict], dict]:
    """Run one system over one SNR's clips: (rates, per-clip records, latency samples)."""
    from rtctl.bench.report import rate_ci95_pct
    from rtctl.protocol.language import CommandKind

    correct = false = false_stops = rejected = oog_accepts = stops = stops_ok = 0
    records = []
    lat = {"denoise_ms": [], "decode_ms": [], "rtf": [], "e2e_ms": []}
    rate = pipe.settings.audio.sample_rate_hz
    hangover_ms = pipe.settings.endpoint.hangover_ms
    for clip in clips:
        res = pipe.process(clip.noisy)
        r = res.recognition
        records.append(
            {
                "truth": clip.command.canonical if clip.command else None,
                "text": clip.text,
                "heard": r.text,
                "command": r.canonical,
                "parsed": _parsed(language, r.text),
                "confidence": r.confidence,
                "member_agreement": r.member_agreement,
                "twin_ratio": r.twin_ratio,
                "reason": r.reason,
                "voice": clip.voice,
                "decode_ms": res.decode_ms,
            }
        )
        lat["denoise_ms"].append(res.denoise_ms)
        lat["decode_ms"].append(res.decode_ms)
        lat["rtf"].append(res.denoise_ms / 1000.0 / (clip.noisy.size / rate))
        if clip.command is None:
            oog_accepts += int(r.command is not None)
            continue
        if r.command is not None:
            lat["e2e_ms"].append(hangover_ms + res.latency_ms)
        if clip.command.kind is CommandKind.STOP:
            stops += 1
            stops_ok += int(r.command == clip.command)
        if r.command is None:
            rejected += 1
        elif r.command == clip.command:
            correct += 1
        else:
            false += 1
            false_stops += int(r.command.kind is CommandKind.STOP)  # the safe direction: the arm halts
    n_in = max(1, n_cmd)
    entry = {
        "accuracy_pct": 100.0 * correct / n_in,
        "accuracy_ci95_pct": rate_ci95_pct(correct, n_cmd),
        "false_command_pct": 100.0 * false / n_in,
        "false_command_ci95_pct": rate_ci95_pct(false, n_cmd),
        # false commands that were a "stop" heard for another command (counted in false_command_pct)
        "false_stop_pct": 100.0 * false_stops / n_in,
        "rejection_pct": 100.0 * rejected / n_in,
        "oog_false_accept_pct": 100.0 * oog_accepts / max(1, n_oog),
        "stop_recall_pct": 100.0 * stops_ok / stops if stops else float("nan"),
        "n_commands": n_cmd,
        "n_out_of_grammar": n_oog,
    }
    return entry, records, lat


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from rtctl.bench.report import print_table, summarize, write_json
    from rtctl.config import load_config
    from rtctl.protocol.language import CommandLanguage
    from speech.pipeline import VoicePipeline
    from speech.training import corpus
    from speech.training.synthesis import (
        HELD_OUT_VOICES,
        TUNING_VOICES,
        VALIDATION_VOICES,
        espeak_available,
        random_voice,
    )

    if getattr(args, "real", None):
        from rtctl.bench import voice_real as bench_real

        return bench_real.run(args, load_config(args.config))
    args.snrs = args.snrs or "20,10,5,0,-5"
    args.front_ends = args.front_ends or "raw,spectral,bp,fusion,enhancer"
    if not espeak_available():
        print("rtctl bench speech: espeak-ng is not installed (Debian: apt-get install -y espeak-ng)")
        return 2
    config = load_config(args.config)
    s = config.speech
    default_engines = dict.fromkeys((s.recognizer.engine, "neural", "pocketsphinx", "both"))
    args.engines = args.engines or ",".join(default_engines)
    language = CommandLanguage.from_config(config)
    rate = s.audio.sample_rate_hz
    n_cmd, n_oog = (200, 80) if args.full else (args.commands, args.oog)
    snrs = [float(v) for v in args.snrs.split(",")]
    # validation voices use tuning seeds: only the held-out run draws from the held-out seed range
    validation = getattr(args, "validation", False)
    voice_set = "validation" if validation else "tuning" if args.tuning else "held-out"
    sets = {"validation": VALIDATION_VOICES, "tuning": TUNING_VOICES, "held-out": HELD_OUT_VOICES}
    voices = sets[voice_set]
    base = corpus.HELD_OUT_SEED_BASE + args.seed if voice_set == "held-out" else args.seed
    rng = np.random.default_rng(base)
    shared: dict = {}
    pipelines = {}
    for engine, fe in systems(args.engines.split(","), args.front_ends.split(",")):
        try:
            pipelines[f"{engine}/{fe}"] = VoicePipeline(s, language, fe, engine, shared=shared)
        except ValueError as exc:
            print(f"skipping {engine}/{fe}: {exc}")
    if not pipelines:
        print("rtctl bench speech: no system could be built")
        return 2
    front_ends = {p.front_end: p.denoise for p in pipelines.values()}
    bank = corpus.babble_bank(s.audio, voices, rng)
    # the utterances: (text, command, voice), fixed across SNRs and systems
    items = [
        (language.spoken(c), c, random_voice(rng, voices))
        for c in corpus.sample_commands(language, n_cmd, rng)
    ]
    oog_pool = corpus.OUT_OF_GRAMMAR + corpus.PARTIAL_COMMANDS
    for k in range(n_oog):
        text = "" if k % 4 == 3 else oog_pool[int(rng.integers(len(oog_pool)))]  # every 4th: noise only
        items.append((text, None, random_voice(rng, voices)))
    t_start = time.perf_counter()
    rows, results, records = [], {}, []
    lat = {n: {"denoise_ms": [], "decode_ms": [], "rtf": [], "e2e_ms": []} for n in pipelines}
    snr_after: dict = {f: {} for f in front_ends}
    endpoint_ok = {}
    listen = f"{s.recognizer.engine}/{s.denoise.front_end}"  # what `rtctl listen` runs
    hangover_ms = s.endpoint.hangover_ms
    for snr in snrs:
        clips = [
            corpus.make_clip(t, c, v, snr, base * 1000 + int(snr) * 7919 + k, s.audio, bank)
            for k, (t, c, v) in enumerate(items)
        ]
        endpoint_ok[snr] = _endpointed(clips, n_cmd, pipelines.get(listen), s, rate)
        for fe, denoise in front_ends.items():  # the paper's measure, per front end
            vals = [_snr_db(c.clean, c.noisy if fe == "raw" else denoise(c.noisy)) for c in clips[:n_cmd]]
            snr_after[fe][snr] = float(np.mean(vals)) if vals else float("nan")
        for name, pipe in pipelines.items():
            entry, recs, latencies = _score(clips, pipe, n_cmd, n_oog, language)
            entry["snr_after_db"] = snr_after[pipe.front_end][snr]
            for k, v in latencies.items():
                lat[name][k] += v
            records += [{"snr_db": snr, "system": name, **r} for r in recs]
            results.setdefault(name, {})[f"{snr:g}"] = entry
            e2e = summarize(latencies["e2e_ms"], (50, 95))
            entry["e2e_p50_ms"], entry["e2e_p95_ms"] = e2e["p50"], e2e["p95"]
            rows.append(
                [
                    f"{snr:g}",
                    name,
                    entry["accuracy_pct"],
                    "{:.1f}-{:.1f}".format(*entry["accuracy_ci95_pct"]),
                    entry["false_command_pct"],
                    "{:.2f}-{:.2f}".format(*entry["false_command_ci95_pct"]),
                    entry["false_stop_pct"],
                    entry["rejection_pct"],
                    entry["oog_false_accept_pct"],
                    entry["stop_recall_pct"],
                    entry["e2e_p50_ms"],
                    entry["e2e_p95_ms"],
                    entry["snr_after_db"],
                ]
            )
    wall_s = time.perf_counter() - t_start
    print_table(
        f"voice commands, {voice_set} voices, {n_cmd} commands + {n_oog} "
        f"out-of-grammar per SNR (engine/front end; shared 2-core machine; 95 % Wilson intervals; "
        "'of which stop': false commands that were a stop, the safe direction)",
        [
            "SNR dB",
            "engine/front end",
            "exact %",
            "exact 95% CI",
            "false %",
            "false 95% CI",
            "of which stop %",
            "rejected %",
            "OOG accept %",
            "stop recall %",
            "e2e p50 ms",
            "e2e p95 ms",
            "SNR after dB",
        ],
        rows,
    )
    timing_rows, timing = [], {}
    for name, pipe in pipelines.items():
        d = {k: summarize(v, (50, 95, 99)) for k, v in lat[name].items()}
        timing[name] = d
        timing_rows.append(
            [
                name,
                d["e2e_ms"]["p50"],
                d["e2e_ms"]["p95"],
                d["decode_ms"]["p50"],
                d["decode_ms"]["p95"],
                d["denoise_ms"]["p50"],
                d["denoise_ms"]["p95"],
                d["rtf"]["p50"],
                d["rtf"]["p95"],
                PAPER["delay_s"].get(pipe.front_end, float("nan")),
            ]
        )
    print_table(
        f"latency over all SNRs (end of speech -> command = {hangover_ms:g} ms hangover + denoise + decode, "
        "accepted commands)",
        [
            "engine/front end",
            "e2e p50 ms",
            "e2e p95 ms",
            "decode p50 ms",
            "decode p95 ms",
            "denoise p50 ms",
            "denoise p95 ms",
            "RTF p50",
            "RTF p95",
            "paper delay s",
        ],
        timing_rows,
    )
    print_table(
        "the paper's measure: SNR of the denoised command audio against the clean speech (dB)",
        ["SNR dB"] + list(front_ends),
        [[f"{snr:g}"] + [snr_after[f][snr] for f in front_ends] for snr in snrs],
    )
    print_table(
        f"`rtctl listen` path: the speech node on the raw stream -> {listen} -> command "
        "(command clips; out-of-grammar clips for the OOG accepts)",
        ["SNR dB", "speech covered %", "exact %", "false %", "exact from a joined decode %", "OOG accepts %",
         "e2e p50 ms", "e2e p95 ms"],
        [[f"{k:g}", v["covered_pct"], v["exact_pct"], v["false_pct"], v["joined_pct"], v["oog_pct"],
          v["e2e_p50_ms"], v["e2e_p95_ms"]] for k, v in endpoint_ok.items()],
    )
    print(
        f"paper: recognition {PAPER['accuracy_raw_pct']} % raw, "
        f"{PAPER['accuracy_fusion_pct']} % after fusion; "
        f"denoising delay {PAPER['delay_s']} s.  Run took {wall_s:.0f} s."
    )
    write_json(
        args.json,
        {
            "benchmark": "speech",
            "voices": voices,
            "held_out": voice_set == "held-out",
            "voice_set": voice_set,
            "seed": args.seed,
            "hangover_ms": hangover_ms,
            "results": results,
            "timing": timing,
            "snr_after_db": {f: {f"{k:g}": v for k, v in d.items()} for f, d in snr_after.items()},
            "listen_path": {f"{k:g}": v for k, v in endpoint_ok.items()},
            "listen_system": listen,
            "paper": PAPER,
            "wall_s": wall_s,
            "machine": "shared 2-core",
            "clips": records,
        },
    )
    return 0
