import argparse
import json

import numpy as np
import pytest

from rtctl.cli import recognize as recognize_cli


def _args(path, **kw):
    ns = argparse.Namespace(wav=str(path), json=True, front_end=None, engine=None, config=None)
    for k, v in kw.items():
        setattr(ns, k, v)
    return ns


@pytest.mark.integration
def test_recognize_prints_one_json_object(tmp_path, capsys, say):
    from speech.audio import write_wav

    path = tmp_path / "cmd.wav"
    write_wav(path, say("charlie mike nine"), 16000)
    assert recognize_cli.run(_args(path, front_end="raw")) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["command"] == "CM9" and out["text"] == "charlie mike nine"
    assert 0.0 < out["confidence"] <= 1.0 and out["latency_ms"] > 0.0
    assert out["front_end"] == "raw" and out["engine"] == "embedding"  # the default engine


@pytest.mark.integration
@pytest.mark.parametrize("engine", ["neural", "pocketsphinx", "both"])
def test_engine_choice_reaches_the_result(tmp_path, capsys, say, engine):
    from speech.audio import write_wav

    path = tmp_path / "cmd.wav"
    write_wav(path, say("charlie mike nine"), 16000)
    status = recognize_cli.run(_args(path, engine=engine))
    out = json.loads(capsys.readouterr().out)
    assert out["engine"] == engine and set(out) >= {"command", "text", "confidence", "latency_ms"}
    assert out["command"] in ("CM9", None) and status == (0 if out["command"] else 1)


@pytest.mark.integration
def test_front_end_choice_reaches_the_result(tmp_path, capsys, say):
    from speech.audio import write_wav

    path = tmp_path / "cmd.wav"
    write_wav(path, say("charlie mike nine"), 16000)
    status = recognize_cli.run(_args(path, front_end="fusion"))
    out = json.loads(capsys.readouterr().out)
    assert out["front_end"] == "fusion" and out["denoise_ms"] > 0.0
    # the fusion may reject (it is not the default: speech/NOTES.md) but never mishears this
    assert out["command"] in ("CM9", None) and status == (0 if out["command"] else 1)


def test_corrupt_wav_is_exit_2_with_reason(tmp_path, capsys):
    path = tmp_path / "bad.wav"
    path.write_bytes(b"RIFF....WAVEnot really")
    assert recognize_cli.run(_args(path)) == 2
    assert "not a readable WAV" in capsys.readouterr().out


def test_front_end_names_and_missing_weights(tmp_path, settings):
    from speech.front_end import build_front_end

    with pytest.raises(ValueError, match="unknown front end"):
        build_front_end("magic", settings)
    empty = settings.model_copy(deep=True)
    empty.denoise.weights_dir = str(tmp_path)
    with pytest.raises(ValueError, match="rtctl train-denoiser"):
        build_front_end("fusion", empty)
    x = np.random.default_rng(0).standard_normal(16000).astype(np.float32) * 0.1
    for name in ("raw", "spectral", "bp", "fusion", "enhancer"):
        y = build_front_end(name, settings)(x)
        assert y.shape == x.shape and np.all(np.isfinite(y))


@pytest.mark.integration
def test_many_files_one_process_one_json_line_each(tmp_path, capsys, say):
    import soundfile

    from speech.audio import write_wav

    wav, flac, bad = tmp_path / "a.wav", tmp_path / "b.flac", tmp_path / "c.wav"
    write_wav(wav, say("charlie mike nine"), 16000)
    soundfile.write(str(flac), say("stop"), 16000, format="FLAC")
    bad.write_bytes(b"RIFF....WAVEnot really")
    status = recognize_cli.run(_args(wav, wav=[str(wav), str(flac), str(bad)]))
    lines = [json.loads(s) for s in capsys.readouterr().out.splitlines()]
    assert [d["file"] for d in lines] == [str(wav), str(flac), str(bad)]
    assert lines[0]["command"] == "CM9" and lines[1]["command"] == "stop"
    assert set(lines[0]) >= {"command", "text", "confidence", "latency_ms", "reason", "engine"}
    assert "not a readable WAV" in lines[2]["error"]
    assert status == 2  # one file was bad input


@pytest.mark.integration
def test_many_files_exit_status_says_whether_any_was_accepted(tmp_path, capsys, say):
    from speech.audio import write_wav

    cmd, quiet = tmp_path / "a.wav", tmp_path / "b.wav"
    write_wav(cmd, say("stop"), 16000)
    write_wav(quiet, np.zeros(16000, np.float32), 16000)
    assert recognize_cli.run(_args(cmd, wav=[str(quiet), str(cmd)], json=False)) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith(f"{quiet}: rejected") and out[1].startswith(f"{cmd}: command stop")
    assert recognize_cli.run(_args(quiet, wav=[str(quiet), str(quiet)], json=False)) == 1
