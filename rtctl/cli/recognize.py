"""`rtctl recognize A.wav [B.flac ...] [--json]`: recognise audio files (an utterance each), print results.

Every file is decoded by the same pipeline in one process (the models load once).  With ``--json``:
one object a line with ``command`` (canonical written form, e.g. "AA3" or "stop", null when
rejected), ``text``, ``confidence``, ``latency_ms`` (denoise + decode), plus ``reason``, the front end
and the engine used; with more than one file also ``file``.  A file that cannot be read gives a
line with ``error`` (and the others are still decoded).  WAV or FLAC.
Exit status, one file: 0 when a command was accepted, 1 when rejected, 2 for bad input; several
files: 2 if any file was bad input, else 0 if any command was accepted, else 1.
"""

from __future__ import annotations

import argparse
import json

from speech.choices import ENGINES, FRONT_ENDS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "wav", nargs="+", help="WAV or FLAC files (any rate, mono or stereo, 8/16/32-bit or float)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object a file (a line each)")
    parser.add_argument(
        "--front-end", choices=FRONT_ENDS, help="denoiser (default [speech.denoise] front_end)"
    )
    parser.add_argument(
        "--engine", choices=ENGINES, help="recognition engine (default [speech.recognizer] engine)"
    )
    parser.add_argument("--config", help="TOML override file")


def run(args: argparse.Namespace) -> int:
    from rtctl.config import ConfigError, load_config
    from rtctl.protocol.language import CommandLanguage
    from speech.audio import AudioFormatError, read_audio
    from speech.pipeline import VoicePipeline

    files = [args.wav] if isinstance(args.wav, str) else list(args.wav)
    try:
        config = load_config(args.config)
        language = CommandLanguage.from_config(config)
        pipeline = VoicePipeline(config.speech, language, args.front_end, args.engine)
    except (ConfigError, ValueError) as exc:
        print(f"rtctl recognize: {exc}")
        return 2
    statuses = []
    for path in files:
        try:
            samples = read_audio(path, config.speech.audio)
        except AudioFormatError as exc:
            statuses.append(2)
            if args.json and len(files) > 1:
                print(json.dumps({"file": path, "error": str(exc)}))
            else:
                print(f"rtctl recognize: {exc}")
            continue
        result = pipeline.process(samples)
        statuses.append(0 if result.recognition.command else 1)
        if args.json:
            out = result.as_json()
            print(json.dumps({"file": path, **out} if len(files) > 1 else out))
        else:
            r = result.recognition
            verdict = f"command {r.canonical}" if r.command else f"rejected ({r.reason})"
            prefix = f"{path}: " if len(files) > 1 else ""
            print(
                f"{prefix}{verdict}: heard {r.text!r}, confidence {r.confidence:.2f}, "
                f"{result.latency_ms:.0f} ms "
                f"({result.front_end}, {result.engine})"
            )
    if 2 in statuses:
        return 2
    return 0 if 0 in statuses else 1
