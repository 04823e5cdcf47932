"""`rtctl listen`: the speech node (microphone, or WAV files) publishing seed/voice/command.

rtctl listen                      # default microphone
rtctl listen --wav cmd.wav        # one file, or --wav DIR for every *.wav in it (sorted)
rtctl listen --front-end fusion --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse

from speech.choices import ENGINES, FRONT_ENDS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--wav", help="WAV file or directory of WAV files instead of the microphone")
    parser.add_argument("--realtime", action="store_true", help="pace WAV input in real time")
    parser.add_argument(
        "--front-end", choices=FRONT_ENDS, help="denoiser (default [speech.denoise] front_end)"
    )
    parser.add_argument(
        "--engine", choices=ENGINES, help="recognition engine (default [speech.recognizer] engine)"
    )
    parser.add_argument("--config", help="TOML override file")
    parser.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="Zenoh listen endpoint (repeatable)"
    )
    parser.add_argument(
        "--connect", action="append", metavar="ENDPOINT", help="Zenoh connect endpoint (repeatable)"
    )
    parser.add_argument(
        "--credentials", help="credentials file (default: [bus.access] credentials_file); logs in as operator"
    )


def run(args: argparse.Namespace) -> int:
    import logging
    import signal
    import threading
    from pathlib import Path

    import numpy as np

    from rtctl.cli.session import SETUP_ERRORS, load_node
    from rtctl.protocol.bus import Role, node_token_key
    from rtctl.protocol.language import CommandLanguage
    from speech.audio import AudioFormatError, MicrophoneSource, noise_floor, read_wav
    from speech.node import main, wav_blocks
    from speech.pipeline import VoicePipeline

    log = logging.getLogger("speech.listen")
    try:
        # the operator's login: the service's ACL lets the operator role put on voice/command only
        node = load_node(args.config, args.credentials)
        config = node.config
        s = config.speech
        pipeline = VoicePipeline(s, CommandLanguage.from_config(config), args.front_end, args.engine)
        stop = threading.Event()
        block = max(1, int(s.audio.sample_rate_hz * s.audio.block_ms / 1000))
        if args.wav:
            path = Path(args.wav)
            files = sorted(path.glob("*.wav")) if path.is_dir() else [path]
            if not files:
                raise AudioFormatError(f"{path}: no .wav files")
            # files are separate utterances: 0.5 s of the noise floor between them (never digital silence)
            gap = noise_floor(int(0.5 * s.audio.sample_rate_hz), s.audio)
            samples = np.concatenate([np.concatenate([read_wav(f, s.audio), gap]) for f in files])
            blocks = wav_blocks(samples, block, s.audio.sample_rate_hz, args.realtime, stop)
        else:
            blocks = MicrophoneSource(s.audio).blocks(stop)
    except (*SETUP_ERRORS, AudioFormatError, ValueError) as exc:
        print(f"rtctl listen: {exc}")
        return 2
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    keys = node.keys
    log.warning(
        "speech node: front end %s, engine %s, publishing on %s",
        pipeline.front_end,
        pipeline.engine,
        keys.voice_command,
    )
    token = node_token_key(keys, Role.OPERATOR, s.node.node_name)  # node_name is checked by the config
    try:
        session = node.open(Role.OPERATOR, listen=args.listen, connect=args.connect)
    except Exception as exc:  # zenoh raises its own ZError for a bad endpoint or a refused login
        print(f"rtctl listen: cannot join the bus: {exc}")
        return 2
    done = main(None, pipeline, blocks, keys, s.node.node_name, session=session, token_key=token,
                wait_for_service_s=s.node.wait_for_service_s)
    for p in done:
        r = p.result.recognition
        if p.message:
            print(f"seq {p.message.seq}: {p.message.command} ({r.text!r}, confidence {r.confidence:.2f})")
        else:
            print(f"rejected: {r.reason} ({r.text!r}, confidence {r.confidence:.2f})")
    return 0
