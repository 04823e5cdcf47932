"""`rtctl bench speech --real DIR`: command recognition on recordings of real people.

DIR is a folder in the manifest format of :mod:`speech.training.real_corpus` (the shared development set, or
a user's own recordings).  ``--part`` picks the speakers: ``validation`` (for choosing models and
thresholds), ``test`` (held out: look once), ``train`` or ``all`` (a user's own folder).

Every trial is one utterance, decoded like `rtctl recognize` does, after 0.3 s of lead and tail; with
``--listen`` it goes through the speech node as `rtctl listen` runs it instead (endpointer, pieces joined
after a rejection) with 1 s of lead and the hangover plus 0.5 s of tail, and end of speech is where the
endpointer put it.
Conditions: ``clean`` (as recorded) and SNRs in dB, mixing noise at the SNR of active speech level
over noise RMS: ``--noise room`` (default: the non-speech stretches of the same part's recordings,
the speakers' own rooms and microphones, so real noise but quiet noise made loud) or ``robot`` (the
synthetic robot noise of speech/training/robot_noise.py).  Noise-only trials are that noise alone, as
recorded under ``clean`` and at the level it has against a median speaker at each SNR.

Reported per condition, system and kind (control word, coordinate, out-of-grammar, noise-only):
exact / false / rejected in % with 95 % Wilson intervals (for out-of-grammar and noise "accepted" is
the false figure); per word and per speaker; end of speech -> command latency p50 / p95 (hangover +
denoise + decode, accepted commands).  The per-trial records go into the JSON for offline threshold
choice (:mod:`speech.training.real_sweep`).
"""

from __future__ import annotations

import time
from collections import Counter, defaultdict

import numpy as np

from speech.training.real_corpus import KINDS


def conditions(text: str) -> list[float | None]:
    """"clean,10,0" -> [None, 10.0, 0.0] (None = as recorded).  ValueError names a bad entry."""
    out: list[float | None] = []
    for tok in (t.strip() for t in text.split(",")):
        if tok.lower() == "clean":
            out.append(None)
            continue
        try:
            v = float(tok)
        except ValueError:
            raise ValueError(f"SNR {tok!r} is neither a number of dB nor 'clean'") from None
        if not -20.0 <= v <= 60.0:
            raise ValueError(f"SNR {v:g} dB is outside -20..60 dB")
        out.append(v)
    if not out:
        raise ValueError("no condition given (e.g. --snrs clean,10)")
    return out


def condition_name(snr: float | None) -> str:
    return "clean" if snr is None else f"{snr:g}dB"


def mix(trial, snr, noise_pool, speech_level_rms, rate, rng, floor_dbfs: float = -50.0,
        lead_s: float = 0.3, tail_s: float = 0.3):
    """The trial's audio (placed with ``lead_s`` / ``tail_s`` around it) in its condition; noise from
    ``noise_pool`` (a long (n,) array)."""
    from speech.training.real_corpus import place
    from speech.training.robot_noise import mix_at_snr

    x = place(trial.audio, rate, lead_s, tail_s, floor_dbfs=floor_dbfs)
    if snr is None:
        return x
    off = int(rng.integers(0, max(1, noise_pool.size - x.size)))
    noise = np.resize(noise_pool[off : off + x.size], x.size)
    if trial.kind == "noise":
        g = speech_level_rms / 10 ** (snr / 20) / (np.sqrt(np.mean(noise.astype(np.float64) ** 2)) + 1e-12)
        return np.clip(x + g * noise, -1, 1).astype(np.float32)
    return np.clip(mix_at_snr(x, noise, snr, rate), -1, 1).astype(np.float32)


def summarize_records(records: list[dict]) -> dict:
    """Rates per kind from per-trial records (``kind``, ``truth``, ``command``): the benchmark's table."""
    from rtctl.bench.report import rate_ci95_pct

    out = {}
    for kind in KINDS:
        rs = [r for r in records if r["kind"] == kind]
        n = len(rs)
        if not n:
            continue
        accepted = sum(r["command"] is not None for r in rs)
        if kind in ("control", "coordinate"):
            exact = sum(r["command"] == r["truth"] for r in rs)
            false = accepted - exact
        else:
            exact, false = 0, accepted
        rejected = n - accepted
        out[kind] = {
            "n": n,
            "exact_pct": 100.0 * exact / n,
            "exact_ci95_pct": rate_ci95_pct(exact, n),
            "false_pct": 100.0 * false / n,
            "false_ci95_pct": rate_ci95_pct(false, n),
            "rejected_pct": 100.0 * rejected / n,
            "rejected_ci95_pct": rate_ci95_pct(rejected, n),
        }
    return out


def per_group(records: list[dict], key: str) -> dict:
    """Per word or speaker: n, exact, false, rejected (%), and the commands heard wrongly."""
    groups = defaultdict(list)
    for r in records:
        groups[r[key]].append(r)
    out = {}
    for g, rs in sorted(groups.items()):
        n = len(rs)
        command_trials = rs[0]["kind"] in ("control", "coordinate")
        exact = sum(r["command"] == r["truth"] for r in rs) if command_trials else 0
        wrong = Counter(r["command"] for r in rs if r["command"] is not None and r["command"] != r["truth"])
        out[str(g)] = {
            "kind": rs[0]["kind"],
            "n": n,
            "exact_pct": 100.0 * exact / n,
            "false_pct": 100.0 * sum(wrong.values()) / n,
            "rejected_pct": 100.0 * sum(r["command"] is None for r in rs) / n,
            "heard_as": dict(wrong.most_common(3)),
        }
    return out


def reference_end_s(clean: np.ndarray, rate_hz: int) -> float | None:
    """Where the speech of a clean placed clip ends (s): the default energy rule's last end of speech on
    it.  Every condition and endpointer setting of a trial is timed against this one end, so e2e from it
    is the operator's latency, whatever the endpointer under test decides."""
    from speech.endpointing import utterances
    from speech.settings import EndpointSettings

    blocks = [clean[i : i + 320] for i in range(0, clean.size, 320)]
    ends = [u.speech_end_s for u in utterances(blocks, EndpointSettings(), rate_hz)]
    return ends[-1] if ends else None


def listen(pipe, samples: np.ndarray, truth: str | None, block: int,
           reference_s: float | None = None) -> dict:
    """One trial through the speech node, as `rtctl listen` decodes a microphone (``block`` samples a
    callback).  ``command``: the first wrong command published if any (a false command), else the
    right one, else None; ``published``: every command; ``e2e_ms``: the chosen command's end of speech
    (the endpointer's) -> publish, and ``e2e_reference_ms`` the same from ``reference_s`` (the clean
    clip's end of speech, :func:`reference_end_s`); ``utterances`` / ``pieces``: what the endpointer
    cut, how many pieces the chosen decode spanned; ``trace``: every piece the node decided (an early
    stop, published while its utterance was open, is one more entry), in order,
    with what it heard and the engine's evidence (posteriors, for the embedding engine), so a false
    command can be traced to the piece that made it."""
    from speech.node import SpeechNode

    blocks = [samples[i : i + block] for i in range(0, samples.size, block)]
    handled = SpeechNode(pipe, lambda _msg: None, first_seq=0).feed(blocks)
    done = [p for p in handled if p.message is not None]
    wrong = [p for p in done if p.result.recognition.canonical != truth]
    pick = wrong[0] if wrong else (done[0] if done else (handled[-1] if handled else None))
    rec = pick.result.recognition if pick is not None else None
    e2e = pick.end_of_speech_to_publish_ms if pick is not None and pick.message else None
    return {
        "command": rec.canonical if rec is not None else None,
        "heard": rec.text if rec is not None else "",
        "confidence": rec.confidence if rec is not None else 0.0,
        "reason": rec.reason if rec is not None else "no_utterance",
        "evidence": dict(getattr(rec, "evidence", ()) or ()),
        "published": [p.result.recognition.canonical for p in done],
        "e2e_ms": e2e,
        "e2e_reference_ms": (e2e + 1000.0 * (pick.speech_end_s - reference_s)
                             if e2e is not None and reference_s is not None else None),
        "decode_ms": sum(p.result.decode_ms for p in handled),
        "utterances": sum(p.result.recognition.reason != "early_stop" for p in handled),
        "pieces": pick.pieces if pick is not None else 0,
        "joined": bool(pick.joined) if pick is not None else False,
        "after_rejected": pick.after_rejected if pick is not None else 0,
        "streamed_ms": sum(p.streamed_ms for p in handled),
        "trace": [_piece(p) for p in handled],
    }


def _piece(p) -> dict:
    """One decided piece of a listen trial, for the JSON records."""
    rec = p.result.recognition
    return {"published": p.message is not None, "command": rec.canonical, "heard": rec.text,
            "reason": rec.reason, "confidence": rec.confidence, "pieces": p.pieces, "joined": bool(p.joined),
            "after_rejected": p.after_rejected, "evidence": dict(getattr(rec, "evidence", ()) or ())}


def _parsed(language, text: str) -> str | None:
    """The command a hypothesis names before any threshold (None: no command)."""
    try:
        return language.parse(text).canonical if text else None
    except ValueError:
        return None


def run(args, config) -> int:
    """The --real benchmark; returns the exit status (2 with a sentence for bad input)."""
    from rtctl.bench.report import print_table, summarize, write_json
    from rtctl.protocol.language import CommandLanguage
    from speech.pipeline import VoicePipeline
    from speech.training.real_corpus import ManifestError, build_trials, read_manifest, room_noise

    s = config.speech
    rate = s.audio.sample_rate_hz
    language = CommandLanguage.from_config(config)
    stop = language.parse("stop").canonical
    try:
        conds = conditions(args.snrs or "clean")
        recordings = read_manifest(args.real)
        rng = np.random.default_rng(args.seed)
        trials = build_trials(
            recordings, language, s.audio, args.part, rng, args.coordinates, args.lone_digits,
            args.noise_trials, args.max_per_word,
            max_per_speaker_word=getattr(args, "max_per_speaker_word", 0),
        )
    except (ManifestError, ValueError) as exc:
        print(f"rtctl bench speech --real: {exc}")
        return 2
    if not any(t.kind in ("control", "coordinate") for t in trials):
        print(f"rtctl bench speech --real: no command recordings in {args.real} (part {args.part})")
        return 2
    shared: dict = {}
    pipelines = {}
    # default: the configured engine (what `rtctl listen` runs) against the synthetic-voice engine
    configured = s.recognizer.engine
    engines = (args.engines or ",".join(dict.fromkeys((configured, "neural")))).split(",")
    front_ends = (args.front_ends or "raw").split(",")
    for engine in engines:
        for fe in front_ends:
            try:
                pipelines[f"{engine}/{fe}"] = VoicePipeline(s, language, fe, engine, shared=shared)
            except ValueError as exc:
                print(f"skipping {engine}/{fe}: {exc}")
    if not pipelines:
        print("rtctl bench speech --real: no system could be built")
        return 2
    speech_clips = [t.audio for t in trials if t.kind in ("control", "out_of_grammar")]
    if args.noise == "robot":
        from speech.training.robot_noise import robot_noise

        noise_pool = robot_noise(60 * rate, rate, np.random.default_rng([args.seed, 7]), [])
        noise_pool = noise_pool.astype(np.float32)
    else:
        noise_pool = room_noise(speech_clips, rate, 60.0, np.random.default_rng([args.seed, 7]))
    from speech.training.robot_noise import active_rms

    level = float(np.median([active_rms(x, rate) for x in speech_clips])) if speech_clips else 0.05
    hangover_ms = s.endpoint.hangover_ms
    block = max(1, int(round(s.audio.block_ms * rate / 1000.0)))
    listening = bool(getattr(args, "listen", False))
    lead_s, tail_s = (1.0, hangover_ms / 1000.0 + 0.5) if listening else (0.3, 0.3)
    counts = Counter(t.kind for t in trials)
    print(
        f"{len(trials)} trials from {args.real} (part {args.part}): "
        + ", ".join(f"{counts[k]} {k}" for k in KINDS)
        + f"; {len({t.speaker for t in trials if t.kind != 'noise'})} speakers; noise: {args.noise}"
    )
    t_start = time.perf_counter()
    records, results, rows, lat_rows = [], {}, [], []
    reference: list[float | None] = []
    for snr in conds:
        cname = condition_name(snr)
        floor = s.audio.noise_floor_dbfs
        mixed = [mix(t, snr, noise_pool, level, rate, np.random.default_rng([args.seed, k, 11]), floor,
                     lead_s, tail_s)
                 for k, t in enumerate(trials)]
        if listening and not reference:  # the clean clips' ends of speech, once for every condition
            reference = [
                reference_end_s(mix(t, None, noise_pool, level, rate, None, floor, lead_s, tail_s), rate)
                for t in trials
            ]
        for name, pipe in pipelines.items():
            recs, e2e, streamed, e2e_ref = [], [], [], []
            t_sys = time.perf_counter()
            print(f"  {cname} {name}: {len(trials)} trials ...", flush=True)
            for k, (t, x) in enumerate(zip(trials, mixed, strict=True)):
                truth = t.command.canonical if t.command is not None else None
                head = {"condition": cname, "system": name, "kind": t.kind, "word": t.word,
                        "speaker": t.speaker, "truth": truth}
                if listening:
                    got = listen(pipe, x, truth, block, reference[k])
                    rec = {**head, **{k: v for k, v in got.items() if k != "evidence"},
                           "parsed": _parsed(language, got["heard"]), **got["evidence"]}
                    if got["e2e_ms"] is not None:
                        e2e.append(got["e2e_ms"])
                        streamed.append(got["streamed_ms"])
                    if got["e2e_reference_ms"] is not None:
                        e2e_ref.append(got["e2e_reference_ms"])
                    recs.append(rec)
                    continue
                res = pipe.process(x)
                r = res.recognition
                rec = {
                    **head,
                    "command": r.canonical,
                    "heard": r.text,
                    "parsed": _parsed(language, r.text),
                    "confidence": r.confidence,
                    "reason": r.reason,
                    "decode_ms": res.decode_ms,
                    "latency_ms": res.latency_ms,
                    **dict(getattr(r, "evidence", ()) or ()),
                }
                if r.command is not None:
                    e2e.append(hangover_ms + res.latency_ms)
                recs.append(rec)
            records += recs
            print(f"  {cname} {name}: done in {time.perf_counter() - t_sys:.0f} s", flush=True)
            entry = {"kinds": summarize_records(recs), "e2e_ms": summarize(e2e, (50, 95)),
                     "streamed_ms": summarize(streamed, (50, 95))}
            if listening:
                entry["e2e_reference_ms"] = summarize(e2e_ref, (50, 95))
                # the safety figure apart: spoken stops heard as stop, timed from the clean end
                stops = [r for r in recs if r["truth"] == r["command"] == stop]
                entry["stop_e2e_reference_ms"] = summarize(
                    [r["e2e_reference_ms"] for r in stops if r["e2e_reference_ms"] is not None], (50, 95))
                entry["early_stops"] = sum(r["reason"] == "early_stop" for r in stops)
            entry["per_word"] = per_group([r for r in recs if r["kind"] != "noise"], "word")
            entry["per_speaker"] = per_group([r for r in recs if r["kind"] in ("control", "coordinate")],
                                             "speaker")
            results.setdefault(name, {})[cname] = entry
            for kind, v in entry["kinds"].items():
                rows.append([cname, name, kind, v["n"],
                             v["exact_pct"] if kind in ("control", "coordinate") else float("nan"),
                             "{:.1f}-{:.1f}".format(*v["exact_ci95_pct"]) if kind in ("control", "coordinate")
                             else "", v["false_pct"], "{:.1f}-{:.1f}".format(*v["false_ci95_pct"]),
                             v["rejected_pct"]])
            ref = entry.get("e2e_reference_ms", {})
            stop_ref = entry.get("stop_e2e_reference_ms", {})
            lat_rows.append([cname, name, entry["e2e_ms"]["p50"], entry["e2e_ms"]["p95"], len(e2e),
                             ref.get("p50", float("nan")), ref.get("p95", float("nan")),
                             stop_ref.get("p50", float("nan")), stop_ref.get("p95", float("nan")),
                             entry.get("early_stops", ""),
                             entry["streamed_ms"]["p50"], entry["streamed_ms"]["p95"]])
    wall_s = time.perf_counter() - t_start
    print_table(
        f"real speakers ({args.real}, part {args.part}): per kind; for out-of-grammar and noise 'false' = "
        "a command was accepted (95 % Wilson intervals)",
        ["condition", "engine/front end", "kind", "n", "exact %", "exact 95% CI", "false %", "false 95% CI",
         "rejected %"],
        rows,
    )
    how = ("the speech node: the endpointer's end of speech -> publish" if listening
           else f"{hangover_ms:g} ms hangover + denoise + decode")
    print_table(
        f"end of speech -> command ({how}; accepted commands); 'from the clean end': the same from where "
        "the trial's clean clip's speech ends (--listen; the operator's latency, whatever the endpointer "
        "decides); 'stops': spoken stops heard as stop, from the clean end ('early': published while "
        "the utterance was open, [speech.endpoint] early_stop_check_ms); 'while speaking': pocketsphinx's "
        "work on the piece before its end (--listen, decode_while_speaking), not in the e2e figure",
        ["condition", "engine/front end", "p50 ms", "p95 ms", "n", "from the clean end p50 ms",
         "from the clean end p95 ms", "stops p50 ms", "stops p95 ms", "early stops",
         "while speaking p50 ms", "while speaking p95 ms"],
        lat_rows,
    )
    for name in pipelines:
        first = results[name][condition_name(conds[0])]
        print_table(
            f"per word, {name}, {condition_name(conds[0])}",
            ["word", "kind", "n", "exact %", "false %", "rejected %", "heard as"],
            [[w, v["kind"], v["n"], v["exact_pct"], v["false_pct"], v["rejected_pct"],
              " ".join(f"{k}:{c}" for k, c in v["heard_as"].items())] for w, v in first["per_word"].items()],
        )
        spk = first["per_speaker"]
        worst = sorted(spk.items(), key=lambda kv: (kv[1]["exact_pct"], -kv[1]["n"]))[:8]
        ex = [v["exact_pct"] for v in spk.values()]
        print(
            f"per speaker, {name}, {condition_name(conds[0])}: {len(spk)} speakers, exact % median "
            f"{np.median(ex):.1f}, lowest "
            + ", ".join(f"{k} {v['exact_pct']:.0f} % of {v['n']}" for k, v in worst)
        )
    print(f"Run took {wall_s:.0f} s.")
    write_json(
        args.json,
        {
            "benchmark": "speech-real",
            "folder": str(args.real),
            "part": args.part,
            "seed": args.seed,
            "noise": args.noise,
            "conditions": [condition_name(c) for c in conds],
            "trials": dict(counts),
            "hangover_ms": hangover_ms,
            "path": "listen" if listening else "recognize",
            "results": results,
            "wall_s": wall_s,
            "machine": "shared 2-core",
            "clips": records,
        },
    )
    return 0
