"""pocketsphinx's phone-loop rejection and the offline threshold choice on real-speaker records."""

import numpy as np
import pytest

from speech.training import real_sweep


@pytest.fixture(scope="module")
def loop_recognizer(language, settings):
    from speech.recognizer import GrammarRecognizer

    loose = settings.recognizer.phone_loop.model_copy(
        update={f"min_ratio_{c}": -6.0 for c in ("target", "control", "motion", "stop")}
    )
    s = settings.recognizer.model_copy(update={"rejection": "phone_loop", "phone_loop": loose})
    return GrammarRecognizer(language, s, settings.audio.sample_rate_hz)


@pytest.mark.integration
def test_phone_loop_accepts_a_clear_command_and_records_its_evidence(loop_recognizer, say):
    r = loop_recognizer.recognize(say("charlie mike nine"))
    assert r.canonical == "CM9" and r.reason == "accepted"
    ev = dict(r.evidence)
    assert -50.0 < ev["loop_ratio_min"] <= ev["loop_ratio_mean"] <= 0.5
    assert ev["shortest_word_ms"] >= 100.0
    assert r.confidence == pytest.approx(np.exp(ev["loop_ratio_min"]))


@pytest.mark.integration
def test_phone_loop_threshold_is_asymmetric(language, settings, say):
    from speech.recognizer import GrammarRecognizer

    strict = settings.recognizer.phone_loop.model_copy(
        update={"min_ratio_target": 0.0, "min_ratio_control": 0.0, "min_ratio_motion": 0.0,
                "min_ratio_stop": -8.0}
    )
    s = settings.recognizer.model_copy(update={"rejection": "phone_loop", "phone_loop": strict})
    g = GrammarRecognizer(language, s, settings.audio.sample_rate_hz)
    target = g.recognize(say("charlie mike nine"))
    assert target.command is None and target.reason == "low_confidence"
    stop = g.recognize(say("stop"))  # the stop threshold is its own (lowest): still accepted
    assert stop.canonical == "stop"


def _rec(kind, truth, parsed, score, cond="clean"):
    return {"condition": cond, "kind": kind, "truth": truth, "parsed": parsed, "s": score}


def test_threshold_search_meets_the_limits_and_keeps_stop_lowest(language):
    recs = (
        [_rec("control", "go", "go", v) for v in (-1.0, -2.0, -3.0, -4.0)]
        + [_rec("control", "go", "up", -5.0)]  # a false command at a low score
        + [_rec("out_of_grammar", None, "go", v) for v in (-4.5, -6.0)]
        + [_rec("control", "stop", "stop", v) for v in (-2.0, -7.0)]
        + [_rec("noise", None, "stop", -8.0)]
        + [_rec("coordinate", "AB3", "AB3", -2.5), _rec("coordinate", "AB3", "AB8", -3.5)]
    )
    grid = np.array([-9.0, -7.5, -6.5, -5.5, -4.8, -4.2, -3.8, -3.2, -2.8, -1.5, 0.0])
    tabs = real_sweep.tables(recs, language, "s", grid)
    best = real_sweep.search(tabs, grid, max_false=0.0, max_oog=0.0, max_noise=0.0)
    th = dict(zip(real_sweep.CLASSES, grid[list(best)], strict=True))
    # go: accepts down to -4 (four exact) but not the oog at -4.5 or the false "up" at -5
    assert -4.5 < th["motion"] <= -4.0
    # target: AB3 at -2.5 in, AB8 at -3.5 out
    assert -3.5 < th["target"] <= -2.5
    # stop: the noise at -8 must stay out; stop at or below every other threshold
    assert -8.0 < th["stop"] <= min(th["motion"], th["target"], th["control"])
    assert th["stop"] <= -7.0


class _Fixed:
    def __init__(self, language, rec):
        self.language, self.rec, self.calls = language, rec, 0

    def recognize(self, samples, raw=None):
        self.calls += 1
        return self.rec


def _recognition(language, text, accepted):
    from speech.recognizer import Recognition

    cmd = language.parse(text) if accepted else None
    reason = "accepted" if accepted else "low_confidence"
    return Recognition(cmd, text, 0.9 if accepted else 0.1, reason, (), 100, 1.0)


@pytest.mark.parametrize(
    ("agreement", "ps_text", "ps_accepts", "expected"),
    [
        ("accepted", "alpha bravo three", False, None),  # pocketsphinx heard it but rejected it
        ("hypothesis", "alpha bravo three", False, "AB3"),  # its decode names the command: enough
        ("hypothesis", "alpha bravo eight", False, None),  # a different command: disagreement
        ("hypothesis", "", False, None),
    ],
)
def test_agreement_by_hypothesis_or_by_acceptance(language, agreement, ps_text, ps_accepts, expected):
    from speech.engines import AgreementRecognizer

    neural = _Fixed(language, _recognition(language, "alpha bravo three", True))
    from speech.recognizer import Recognition

    nothing = Recognition(None, "", 0.0, "no_hypothesis", (), 100, 1.0)
    ps = _Fixed(language, _recognition(language, ps_text, ps_accepts) if ps_text else nothing)
    r = AgreementRecognizer(neural, ps, agreement).recognize(np.zeros(1600, np.float32))
    assert r.canonical == expected


def test_agreement_never_holds_back_a_stop(language):
    from speech.engines import AgreementRecognizer

    neural = _Fixed(language, _recognition(language, "stop", True))
    ps = _Fixed(language, _recognition(language, "go", True))
    r = AgreementRecognizer(neural, ps, "hypothesis").recognize(np.zeros(1600, np.float32))
    assert r.canonical == "stop" and ps.calls == 0


@pytest.mark.integration
def test_real_speech_example_config_builds_and_recognizes(say):
    from pathlib import Path

    from rtctl.config import load_config
    from rtctl.protocol.language import CommandLanguage
    from speech.pipeline import VoicePipeline

    path = Path(__file__).resolve().parents[2] / "config" / "examples" / "real-speech.toml"
    config = load_config(str(path))
    assert config.speech.recognizer.engine == "both" and config.speech.recognizer.agreement == "hypothesis"
    pipe = VoicePipeline(config.speech, CommandLanguage.from_config(config))
    assert pipe.recognizer.neural.decoder is not None  # recognizer_real.pt found in speech/weights
    r = pipe.process(say("stop")).recognition
    assert r.canonical == "stop"


def test_fine_tuning_settings_refuse_bad_fractions():
    from pydantic import ValidationError

    from speech.settings import RealTraining

    with pytest.raises(ValidationError, match="must not exceed 1"):
        RealTraining(real_fraction=0.8, spliced_fraction=0.3)
