"""Voices of several synthesisers behind one name scheme; the benchmark's voice sets stay apart."""

import shutil

import numpy as np
import pytest

from speech.training import synthesis
from speech.training.synthesis import SynthesisError, Voice


def test_voice_names_pick_the_synthesiser():
    assert synthesis.synthesiser_of("en-us+m3") == "espeak-ng"
    assert synthesis.synthesiser_of("flite:slt") == "flite"
    assert synthesis.synthesiser_of("festival:kal_diphone") == "festival"
    with pytest.raises(SynthesisError, match="unknown synthesiser 'sapi'"):
        synthesis.synthesiser_of("sapi:david")


def test_voice_sets_are_disjoint_and_the_training_pool_has_no_benchmark_voice():
    tuning, held, val = (
        set(v) for v in (synthesis.TUNING_VOICES, synthesis.HELD_OUT_VOICES, synthesis.VALIDATION_VOICES)
    )
    assert not tuning & held and not tuning & val and not held & val
    pool = set(synthesis.voices_of(synthesis.SYNTHESISERS))
    assert tuning <= pool and not pool & (held | val)
    assert {"flite:slt", "festival:cmu_us_slt_arctic_hts"} <= pool
    # the benchmark speaks with espeak-ng only
    assert {synthesis.synthesiser_of(v) for v in held | val} == {"espeak-ng"}


def _parts(voice):
    dialect, _, variant = voice.partition("+")
    return dialect, variant


def test_the_variant_pool_has_no_held_out_or_validation_variant_or_dialect():
    wide = synthesis.voices_of(["espeak-ng"], espeak_variants=True)
    assert synthesis.voices_of(["espeak-ng"]) == synthesis.TUNING_VOICES  # off: the tuning pool exactly
    assert wide[: len(synthesis.TUNING_VOICES)] == synthesis.TUNING_VOICES
    # four tuning voices are also dialect x variant pairs: in the pool twice (recognizer_wide.pt's pool)
    twice = {v for v in wide if wide.count(v) > 1}
    assert twice == {"en-us+m3", "en-us+f5", "en-us+klatt", "en-us+f1"} and len(set(wide)) == len(wide) - 4
    benchmark = synthesis.HELD_OUT_VOICES + synthesis.VALIDATION_VOICES
    benchmark_variants = {_parts(v)[1] for v in benchmark} - {""}
    assert benchmark_variants == {
        "m1", "f2", "klatt3", "m6", "f4", "m2", "m4", "f3", "klatt2", "m7", "m5", "klatt4"
    }
    assert not benchmark_variants & set(synthesis.TRAINING_VARIANTS)
    # the held-out voices' own dialects (en-us-nyc, en-gb-x-gbclan) are never spoken in training
    assert not {"en-us-nyc", "en-gb-x-gbclan"} & set(synthesis.TRAINING_DIALECTS)
    assert not set(wide) & set(benchmark)


def test_every_training_variant_and_dialect_exists_in_espeak_ng():
    """espeak-ng falls back to the plain voice for an unknown variant without an error: check the names."""
    import subprocess

    if not synthesis.espeak_available():
        pytest.skip("espeak-ng not installed")
    variants = subprocess.run(["espeak-ng", "--voices=variant"], capture_output=True, text=True, check=True)
    known = {line.split()[4].removeprefix("!v/") for line in variants.stdout.splitlines()[1:] if line.split()}
    assert set(synthesis.TRAINING_VARIANTS) <= known, set(synthesis.TRAINING_VARIANTS) - known
    english = subprocess.run(["espeak-ng", "--voices=en"], capture_output=True, text=True, check=True)
    languages = {line.split()[1] for line in english.stdout.splitlines()[1:] if line.split()}
    assert set(synthesis.TRAINING_DIALECTS) <= languages, set(synthesis.TRAINING_DIALECTS) - languages


def test_missing_synthesiser_names_its_debian_packages(monkeypatch, settings):
    real = shutil.which
    monkeypatch.setattr(shutil, "which", lambda name: None if name == "flite" else real(name))
    missing = synthesis.missing_synthesisers(["flite"])
    assert missing == ["flite (Debian: apt-get install -y flite)"]
    with pytest.raises(SynthesisError, match="flite is not installed"):
        synthesis.synthesize("stop", Voice("flite:slt"), settings.audio)


def test_pitch_and_speed_map_onto_other_synthesisers():
    slow, fast = Voice("flite:awb", 100, 50), Voice("flite:awb", 250, 50)
    assert synthesis._stretch(slow) > 1.0 > synthesis._stretch(fast)
    assert synthesis._f0_hz(Voice("flite:awb", pitch=50)) == pytest.approx(131.0)
    assert synthesis._f0_hz(Voice("flite:awb", pitch=99)) > 1.3 * 131.0
    assert synthesis._f0_hz(Voice("festival:cmu_us_slt_arctic_hts")) is None  # no pitch control


def _have(program):
    if shutil.which(program) is None:
        pytest.skip(f"{program} not installed (training only; not in .ci/setup)")


@pytest.mark.parametrize("name", synthesis.FLITE_VOICES + synthesis.FESTIVAL_VOICES)
def test_every_training_voice_speaks_at_16_khz(name, settings):
    _have(synthesis.synthesiser_of(name))
    x = synthesis.synthesize("alpha bravo three", Voice(name, 160, 50), settings.audio)
    assert x.dtype == np.float32 and 0.6 < x.size / settings.audio.sample_rate_hz < 4.0
    assert np.sqrt(np.mean(x**2)) > 0.01  # speech, not the -50 dBFS floor


def test_batched_festival_keeps_the_order_and_the_speed(settings):
    _have("festival")
    v = Voice("festival:kal_diphone", 175, 50)
    reqs = [("stop", v), ("alpha bravo three", v), ("stop", v), ("alpha bravo three", Voice(v.name, 90, 50))]
    a, b, c, slow = synthesis.synthesize_many(reqs, settings.audio, chunk=3)  # two festival processes
    assert np.array_equal(a, c) and b.size > 1.5 * a.size
    assert slow.size > 1.4 * b.size  # 175 / 90 wpm: durations stretched
