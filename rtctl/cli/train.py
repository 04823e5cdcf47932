"""`rtctl train-denoiser`: build training data, train the paper's BP networks and our enhancer, write weights.

Data: espeak-ng commands and out-of-grammar phrases spoken by the tuning
voices (never the benchmark's held-out voices), mixed with synthetic robot
noise at -5..20 dB with leading noise (:mod:`speech.training.train`, :mod:`speech.training.robot_noise`).
Everything derives from ``--seed``; the same seed, code and espeak-ng version
give the same weights (torch runs single-threaded with deterministic algorithms).

Writes ``bp.npz``, ``fusion.npz``, ``enhancer.npz``, ``verifier.pt`` (the
word verifier of :mod:`speech.verifier`), ``recognizer.pt`` and ``recognizer_wide.pt`` (the neural
recognizer of :mod:`speech.neural` and its second ensemble member, trained by
:mod:`speech.training.neural_train`;
``--only recognizer``, ``--only recognizer_wide``) and ``training.json`` (parameters,
losses, epochs, timings) to the weights
directory (default: speech/weights, committed).  The third ensemble member,
``recognizer_wide_s6.pt``, is ``--only recognizer_wide --seed 6 --out DIR``'s
``recognizer_wide.pt`` under that name (its ``training.json`` entry says so).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from speech.training.train import DEFAULT_STEPS, STEPS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="TOML override file")
    parser.add_argument("--seed", type=int, help="random seed (default [speech.training] seed)")
    parser.add_argument("--utterances", type=int, help="training utterances (default [speech.training])")
    parser.add_argument("--out", help="weights directory (default speech/weights)")
    parser.add_argument("--only", action="append", choices=STEPS, help="train only this network (repeatable)")
    parser.add_argument(
        "--real-data", metavar="DIR",
        help="real recordings in the manifest format (recognizer_real: e.g. /work/shared/data/realspeech)",
    )
    parser.add_argument(
        "--embedding-cache", metavar="FILE.npz",
        help="embedding: read the examples' embeddings from FILE (the first draw; FILE_draw1.npz ... the "
        "others; coordinate_reader: FILE_reader.npz) or write them there (a refit takes minutes)",
    )



def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from rtctl.config import load_config
    from rtctl.protocol.language import CommandLanguage
    from speech.front_end import DEFAULT_WEIGHTS_DIR, WEIGHT_FILES
    from speech.spectral_subtraction import SpectralSubtraction
    from speech.training.synthesis import espeak_available
    from speech.training.train import (
        bp_dataset,
        build_clips,
        train_bp,
        train_enhancer,
        train_verifier,
        wide_settings,
    )

    if not espeak_available():
        print("rtctl train-denoiser: espeak-ng is not installed (Debian: apt-get install -y espeak-ng)")
        return 2
    config = load_config(args.config)
    settings = config.speech
    t = settings.training
    seed = t.seed if args.seed is None else args.seed
    n = t.n_utterances if args.utterances is None else args.utterances
    out = Path(args.out) if args.out else DEFAULT_WEIGHTS_DIR
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    language = CommandLanguage.from_config(config)
    ss = SpectralSubtraction(settings.denoise.spectral, settings.audio.sample_rate_hz)
    report: dict = {
        "seed": seed,
        "utterances": n,
        "training": t.model_dump(),
        "spectral_subtraction": settings.denoise.spectral.model_dump(),
    }
    steps = set(args.only or DEFAULT_STEPS)
    real_data = getattr(args, "real_data", None)
    for needs_real in ("recognizer_real", "embedding", "coordinate_reader"):
        if needs_real in steps and not real_data:
            print(f"rtctl train-denoiser: --only {needs_real} needs --real-data DIR (a manifest folder)")
            return 2
    if steps & {"recognizer", "recognizer_wide"}:  # say so before hours of other training, not after
        from speech.training.synthesis import missing_synthesisers

        missing = missing_synthesisers(t.recognizer_synthesisers)
        if missing:
            print(
                "rtctl train-denoiser: the recognizer's training voices need " + "; ".join(missing) + ".  "
                "Install it, or leave it out of [speech.training] recognizer_synthesisers in a --config file "
                "(the shipped weights were trained with " + ", ".join(t.recognizer_synthesisers) + ")"
            )
            return 2
        from speech import neural
        from speech.training.neural_train import emphasis_pools

        for words, key in (
            (t.recognizer_emphasis_words, "[speech.training] recognizer_emphasis_words"),
            (t.wide_recognizer.emphasis_words, "[speech.training.wide_recognizer] emphasis_words"),
        ):
            try:
                emphasis_pools(language, words, neural.phrases(language), key)
            except ValueError as exc:
                print(f"rtctl train-denoiser: {exc}")
                return 2
    t0 = time.perf_counter()
    clips = []
    if steps & {"bp", "fusion", "enhancer"}:
        clips = build_clips(settings, language, n, seed)
        report["data_s"] = time.perf_counter() - t0
        print(f"built {len(clips)} clips in {report['data_s']:.1f} s")
    old = out / "training.json"
    if args.only and old.exists():  # keep the record of the networks not retrained
        report = {**json.loads(old.read_text()), **report}
    for name, fusion in (("bp", False), ("fusion", True)):
        if name not in steps:
            continue
        t1 = time.perf_counter()
        x, y = bp_dataset(
            clips, ss, fusion, t.max_samples, np.random.default_rng(seed + (1 if fusion else 0))
        )
        net, stats = train_bp(x, y, t, seed)
        net.save(out / WEIGHT_FILES[name])
        stats["train_s"] = time.perf_counter() - t1
        report[name] = stats
        print(
            f"{name}: {stats['epochs']} epochs, MSE {stats['final_mse']:.5f} "
            f"(goal {t.error_goal}, reached: {stats['goal_reached']}), {stats['train_s']:.1f} s"
        )
    if "enhancer" in steps:
        t1 = time.perf_counter()
        enh, stats = train_enhancer(clips, ss, t.enhancer_epochs, seed)
        enh.save(out / WEIGHT_FILES["enhancer"])
        stats["train_s"] = time.perf_counter() - t1
        report["enhancer"] = stats
        print(
            f"enhancer: {stats['epochs']} epochs, MSE {stats['final_mse']:.5f}, {stats['parameters']} "
            f"parameters, {stats['train_s']:.1f} s"
        )
    if "verifier" in steps:
        t1 = time.perf_counter()
        # the verifier also sees nearly clean speech (60 dB): it must not call clean words garbage
        vclips = build_clips(
            settings, language, t.verifier_utterances, seed + 7, snrs=(-5.0, 0.0, 5.0, 10.0, 20.0, 30.0, 60.0)
        )
        verifier, stats = train_verifier(vclips, language, settings, t.verifier_epochs, seed)
        verifier.save(out / "verifier.pt")
        stats["train_s"] = time.perf_counter() - t1
        report["verifier"] = stats
        print(
            f"verifier: {stats['patches']} word patches, validation accuracy {stats['val_accuracy']:.3f}, "
            f"{stats['parameters']} parameters, {stats['train_s']:.1f} s"
        )
    for name, member in (("recognizer", settings), ("recognizer_wide", wide_settings(settings))):
        if name not in steps:
            continue
        from speech import neural
        from speech.training import corpus
        from speech.training.neural_train import train_recognizer

        t1 = time.perf_counter()
        # the benchmark's out-of-grammar sentences and partial commands are never training data
        exclude = set(corpus.OUT_OF_GRAMMAR) | set(corpus.PARTIAL_COMMANDS)
        net, classes, hyper, stats = train_recognizer(member, language, seed, exclude)
        neural.save_state(out / f"{name}.pt", net, classes, hyper)
        stats["train_s"] = time.perf_counter() - t1
        report[name] = stats
        print(
            f"{name}: {stats['steps']} steps, CTC loss {stats['final_loss']:.3f}, {stats['parameters']} "
            f"parameters, {stats['train_s']:.1f} s"
        )
    if "recognizer_real" in steps:
        from speech import neural
        from speech.training.real_corpus import ManifestError
        from speech.training.real_train import fine_tune

        t1 = time.perf_counter()
        try:
            def checkpoint(net, classes, hyper, step):
                neural.save_state(out / f"recognizer_real_step{step}.pt", net, classes, hyper)

            net, classes, hyper, stats = fine_tune(settings, language, real_data, seed, checkpoint=checkpoint)
        except (ManifestError, ValueError) as exc:
            print(f"rtctl train-denoiser: {exc}")
            return 2
        neural.save_state(out / "recognizer_real.pt", net, classes, hyper)
        stats["train_s"] = time.perf_counter() - t1
        stats["seed"] = seed
        report["recognizer_real"] = stats
        print(
            f"recognizer_real: {stats['steps']} steps, CTC loss {stats['final_loss']:.3f}, "
            f"{stats['train_s']:.1f} s"
        )
    if "embedding" in steps:
        from speech.embedding import classes as embedding_classes
        from speech.embedding import save_classifier
        from speech.training.embedding_train import train_embedding, train_words
        from speech.training.real_corpus import ManifestError

        t1 = time.perf_counter()
        try:
            cache = getattr(args, "embedding_cache", None)
            nets, stats = train_embedding(settings, language, real_data, seed, cache=cache,
                                          members=t.embedding_members, draws=t.embedding_example_draws)
            word_cache = cache.replace(".npz", "_words.npz") if cache else None
            word_net, word_classes, word_stats = train_words(
                settings, language, real_data, seed, cache=word_cache
            )
            stats.update(word_stats)
        except (ManifestError, ValueError) as exc:
            print(f"rtctl train-denoiser: {exc}")
            return 2
        stats["train_s"] = time.perf_counter() - t1
        stats["seed"] = seed
        save_classifier(out / "embedding_classifier.pt", nets[0], embedding_classes(),
                        {"width": stats["width"]}, stats, words=(word_net, word_classes, {"width": 128}),
                        members=nets[1:])
        report["embedding"] = stats
        print(f"embedding: {stats['examples']} examples, loss {stats['final_loss']:.3f}, "
              f"{stats['train_s']:.1f} s")
    if "coordinate_reader" in steps:
        from speech.coordinate_reader import save_reader
        from speech.training.reader_train import train_reader
        from speech.training.real_corpus import ManifestError

        t1 = time.perf_counter()
        try:
            cache = getattr(args, "embedding_cache", None)
            nets, words, stats = train_reader(
                settings, language, real_data, seed, t.reader_sequences, members=t.reader_members,
                epochs=t.reader_epochs, cache=cache.replace(".npz", "_reader.npz") if cache else None,
            )
        except (ManifestError, ValueError) as exc:
            print(f"rtctl train-denoiser: {exc}")
            return 2
        stats["train_s"] = time.perf_counter() - t1
        stats["seed"] = seed
        save_reader(out / "coordinate_reader.pt", nets, words, {"width": 128, "hidden": 96}, stats)
        report["coordinate_reader"] = stats
        print(f"coordinate_reader: {stats['reader_sequences']} coordinates, {len(nets)} reader(s), "
              f"CTC loss {stats['reader_final_loss']:.3f}, {stats['train_s']:.1f} s")
    report["total_s"] = time.perf_counter() - t0
    (out / "training.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    print(f"wrote weights to {out} in {report['total_s']:.1f} s")
    return 0
