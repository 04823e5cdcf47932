"""The speech node publishes a command parsed from a WAV file on Zenoh (real peers on loopback)."""

import socket
import threading
import time

import numpy as np
import pytest

pytestmark = pytest.mark.integration


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_node_publishes_voice_command_from_wav(tmp_path, config, language, say):
    import zenoh

    from rtctl.protocol.bus import Keys, zenoh_config
    from rtctl.protocol.messages import VoiceCommandMessage, decode
    from speech.audio import read_wav, write_wav
    from speech.node import main, wav_blocks
    from speech.pipeline import VoicePipeline

    s = config.speech
    wav = tmp_path / "cmd.wav"
    write_wav(wav, np.concatenate([say("alpha bravo three"), np.zeros(8000, np.float32)]), 16000)
    samples = read_wav(wav, s.audio)
    keys = Keys(config.bus.key_prefix)
    ep = f"tcp/127.0.0.1:{_free_port()}"
    got, alive = [], threading.Event()
    arrived = threading.Event()

    def on_command(sample):
        got.append(decode(VoiceCommandMessage, bytes(sample.payload.to_bytes())))
        arrived.set()

    def on_alive(sample):
        if str(sample.key_expr) == keys.alive(s.node.node_name):
            alive.set()

    def blocks():
        # audio starts only once the node's liveliness token reached us: the peers are connected
        assert alive.wait(20.0), "speech node liveliness token never arrived"
        yield from wav_blocks(samples, 320, 16000)

    pipeline = VoicePipeline(s, language, "raw")
    with zenoh.open(zenoh_config(config.bus, listen=[ep], connect=[])) as sub_session:
        sub = sub_session.declare_subscriber(keys.voice_command, on_command)
        live = sub_session.liveliness().declare_subscriber(keys.alive_all, on_alive)
        before = time.time()
        done = main(
            zenoh_config(config.bus, listen=[], connect=[ep]), pipeline, blocks(), keys, s.node.node_name
        )
        assert arrived.wait(10.0), f"no command arrived; node results: {[d.result.recognition for d in done]}"
        live.undeclare()
        sub.undeclare()
    msg = got[0]
    assert msg.command == "AB3" and msg.text == "alpha bravo three" and msg.sender == s.node.node_name
    assert 0.0 < msg.confidence <= 1.0
    assert msg.seq == done[0].message.seq
    # the utterance ended inside the 3 s file, which was processed after `before`
    assert before - 5.0 < msg.audio_end_time_s < time.time()


def test_seq_counts_up_per_published_command(config, language, say):
    from speech.node import SpeechNode, wav_blocks
    from speech.pipeline import VoicePipeline

    sent = []
    node = SpeechNode(VoicePipeline(config.speech, language, "raw"), sent.append, first_seq=41)
    gap = np.zeros(8000, np.float32) + np.float32(1e-3)
    audio = np.concatenate(
        [say("stop"), gap, say("the weather is nice today"), gap, say("charlie mike nine"), gap]
    )
    done = node.feed(wav_blocks(audio, 320, 16000))
    published = [d.message for d in done if d.message]
    assert [m.command for m in published] == ["stop", "CM9"]
    assert [m.seq for m in published] == [41, 42]
    assert len(sent) == 2


def test_rtctl_listen_logs_in_as_operator_and_reaches_an_acl_enforcing_service(tmp_path, config, say):
    """`rtctl listen --wav` against the service's session with passwords and the ACL (as `rtctl run`)."""
    import argparse

    from rtctl.cli import listen as cli
    from rtctl.config import load_config
    from rtctl.protocol.bus import Keys, Role
    from rtctl.protocol.messages import VoiceCommandMessage, decode
    from safety.access import generate_credentials, load_credentials, open_service_session
    from safety.liveliness import declare_node_token
    from speech.audio import write_wav

    creds_path = generate_credentials(tmp_path / "credentials.toml")
    ep = f"tcp/127.0.0.1:{_free_port()}"
    override = tmp_path / "bus.toml"
    override.write_text(
        f'[bus]\nservice_endpoints = ["{ep}"]\n[bus.access]\ncredentials_file = "{creds_path}"\n'
    )
    cfg = load_config(override)
    keys = Keys(cfg.bus.key_prefix)
    wav = tmp_path / "cmd.wav"
    write_wav(wav, np.concatenate([say("stop"), np.zeros(8000, np.float32) + np.float32(1e-3)]), 16000)
    got, arrived = [], threading.Event()

    def on_command(sample):
        got.append(decode(VoiceCommandMessage, bytes(sample.payload.to_bytes())))
        arrived.set()

    service = open_service_session(cfg.bus, load_credentials(creds_path))  # enforces passwords + ACL
    try:
        sub = service.declare_subscriber(keys.voice_command, on_command)
        token = declare_node_token(service, keys, Role.SERVICE, "test-service")
        args = argparse.Namespace(
            wav=str(wav), realtime=False, front_end=None, engine=None, config=str(override),
            listen=None, connect=None, credentials=None,
        )
        assert cli.run(args) == 0
        assert arrived.wait(10.0), "the operator-role speech node's command never reached the service"
        assert got[0].command == "stop" and got[0].sender == cfg.speech.node.node_name
        token.undeclare()
        sub.undeclare()
    finally:
        service.close()
