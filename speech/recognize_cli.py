"""`rtctl recognize FILE.wav [--json]`: recognise one WAV file (one utterance) and print the result.

With ``--json``: one object with ``command`` (canonical written form, e.g.
"AA3" or "stop", null when rejected), ``text``, ``confidence``,
``latency_ms`` (denoise + decode), plus ``reason``, the front end and the engine used.
Exit status 0 when a command was accepted, 1 when rejected, 2 for bad input.
"""

from __future__ import annotations

import argparse
import json

from speech.engines import ENGINES
from speech.front_end import FRONT_ENDS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("wav", help="WAV file (any rate, mono or stereo, 8/16/32-bit or float)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--front-end", choices=FRONT_ENDS, help="denoiser (default [speech.denoise] front_end)"
    )
    parser.add_argument(
        "--engine", choices=ENGINES, help="recognition engine (default [speech.recognizer] engine)"
    )
    parser.add_argument("--config", help="TOML override file")


def run(args: argparse.Namespace) -> int:
    from rtctl.config import ConfigError, load_config
    from rtctl.language import CommandLanguage
    from speech.audio import AudioFormatError, read_wav
    from speech.pipeline import VoicePipeline

    try:
        config = load_config(args.config)
        samples = read_wav(args.wav, config.speech.audio)
        pipeline = VoicePipeline(config.speech, CommandLanguage.from_config(config), args.front_end, args.engine)
    except (ConfigError, AudioFormatError, ValueError) as exc:
        print(f"rtctl recognize: {exc}")
        return 2
    result = pipeline.process(samples)
    if args.json:
        print(json.dumps(result.as_json()))
    else:
        r = result.recognition
        verdict = f"command {r.canonical}" if r.command else f"rejected ({r.reason})"
        print(
            f"{verdict}: heard {r.text!r}, confidence {r.confidence:.2f}, {result.latency_ms:.0f} ms "
            f"({result.front_end}, {result.engine})"
        )
    return 0 if result.recognition.command else 1
