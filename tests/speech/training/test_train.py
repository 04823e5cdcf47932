"""`rtctl train-denoiser` is reproducible from its seed and writes loadable weights (tiny run)."""

import argparse
import json

import numpy as np
import pytest

from rtctl.cli import train

pytestmark = pytest.mark.integration

TINY = """
[speech.training]
n_utterances = 4
max_epochs = 3
max_samples = 400
batch_size = 64
enhancer_epochs = 2
verifier_utterances = 6
verifier_epochs = 1
recognizer_utterances = 6
recognizer_steps = 1
recognizer_batch = 4
recognizer_hidden = 8
recognizer_channels = 8
recognizer_synthesisers = ["espeak-ng"]  # CI has espeak-ng only (flite / festival are training extras)
"""
TINY_WIDE = "[speech.training.wide_recognizer]\nutterances = 5\nsteps = 1\nhidden = 6\nchannels = 6\n"


def _train(tmp_path, name, seed):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY + TINY_WIDE)
    out = tmp_path / name
    args = argparse.Namespace(config=str(cfg), seed=seed, utterances=None, out=str(out), only=None)
    assert train.run(args) == 0
    return out


def test_same_seed_same_weights_and_they_load(tmp_path, settings, espeak):
    from speech.bp_network import BPNetwork
    from speech.enhancer import Enhancer
    from speech.spectral_subtraction import SpectralSubtraction

    a, b, c = _train(tmp_path, "a", 11), _train(tmp_path, "b", 11), _train(tmp_path, "c", 12)
    for f in ("bp.npz", "fusion.npz", "enhancer.npz"):
        with np.load(a / f) as x, np.load(b / f) as y, np.load(c / f) as z:
            assert all(np.array_equal(x[k], y[k]) for k in x.files), f
            assert not all(np.array_equal(x[k], z[k]) for k in x.files), f"{f}: another seed, same weights"
    net = BPNetwork.load(a / "bp.npz")
    assert net.w1.shape == (10, 10)  # the paper's 10 hidden neurons
    Enhancer.load(a / "enhancer.npz", SpectralSubtraction(settings.denoise.spectral))
    from speech.verifier import Verifier

    assert "<garbage>" in Verifier.load(a / "verifier.pt").classes
    from rtctl.protocol.language import CommandLanguage
    from speech.neural import NeuralDecoder

    assert NeuralDecoder.load(a / "recognizer.pt", CommandLanguage()).classes[-1] == "<garbage>"
    assert NeuralDecoder.load(a / "recognizer_wide.pt", CommandLanguage()).classes[-1] == "<garbage>"
    report = json.loads((a / "training.json").read_text())
    assert report["bp"]["epochs"] <= 3 and report["seed"] == 11
    assert report["training"]["momentum"] == 0.8 and report["training"]["learning_rate"] == 0.002


def test_missing_synthesiser_is_named_before_training(tmp_path, monkeypatch, capsys):
    import shutil

    real = shutil.which
    monkeypatch.setattr(shutil, "which", lambda name: None if name == "festival" else real(name))
    cfg = tmp_path / "pool.toml"
    cfg.write_text('[speech.training]\nrecognizer_synthesisers = ["espeak-ng", "festival"]\n')
    out = tmp_path / "w"
    args = argparse.Namespace(config=str(cfg), seed=1, utterances=None, out=str(out), only=["recognizer"])
    if shutil.which("espeak-ng") is None:
        pytest.skip("espeak-ng not installed (.ci/setup installs it)")
    assert train.run(args) == 2
    msg = capsys.readouterr().out
    assert "festival" in msg and "apt-get install -y festival" in msg and "recognizer_synthesisers" in msg
    assert not (out / "recognizer.pt").exists()


def test_unknown_emphasis_word_is_named_before_training(tmp_path, capsys):
    cfg = tmp_path / "emph.toml"
    cfg.write_text(
        '[speech.training.wide_recognizer]\nemphasis_words = ["five", "niner"]\nemphasis_fraction = 0.3\n'
    )
    out = tmp_path / "w"
    args = argparse.Namespace(
        config=str(cfg), seed=1, utterances=None, out=str(out), only=["recognizer_wide"]
    )
    assert train.run(args) == 2
    msg = capsys.readouterr().out
    assert "'niner'" in msg and "[speech.training.wide_recognizer] emphasis_words" in msg
    assert not (out / "recognizer_wide.pt").exists()


def test_the_wide_member_is_the_recognizer_trained_with_its_settings(tmp_path, espeak):
    """`--only recognizer_wide` = `--only recognizer` with [speech.training.wide_recognizer]'s values in
    the recognizer_* keys (how the shipped recognizer_wide.pt was trained, speech/NOTES.md)."""
    import torch

    wide = TINY + TINY_WIDE
    plain = (
        TINY.replace("recognizer_utterances = 6", "recognizer_utterances = 5")
        .replace("recognizer_hidden = 8", "recognizer_hidden = 6")
        .replace("recognizer_channels = 8", "recognizer_channels = 6")
        + "recognizer_espeak_variants = true\n"
    )
    outs = []
    for name, body, only in (("wide", wide, "recognizer_wide"), ("plain", plain, "recognizer")):
        cfg = tmp_path / f"{name}.toml"
        cfg.write_text(body)
        out = tmp_path / name
        args = argparse.Namespace(config=str(cfg), seed=3, utterances=None, out=str(out), only=[only])
        assert train.run(args) == 0
        outs.append(out / f"{only}.pt")
    a, b = (torch.load(p, weights_only=True) for p in outs)
    assert a["__hyper__"] == b["__hyper__"] == {"hidden": 6, "channels": 6}
    assert all(torch.equal(a[k], b[k]) for k in a if not k.startswith("__"))
    report = json.loads((tmp_path / "wide" / "training.json").read_text())
    assert (
        report["recognizer_wide"]["espeak_variants"] is True and report["recognizer_wide"]["utterances"] == 5
    )
