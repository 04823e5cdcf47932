import numpy as np

from speech.endpointing import utterances
from speech.settings import EndpointSettings

RATE_HZ = 16000
FRAME_TOL_S = 0.03  # endpoint times are 10 ms frames; allow 3


def _stream(segments, seed=0):
    """[(duration_s, amplitude)] of bursts (amplitude 0 = background), with background noise."""
    rng = np.random.default_rng(seed)
    parts = []
    for dur, amp in segments:
        n = int(dur * RATE_HZ)
        tone = amp * np.sin(2 * np.pi * 300 * np.arange(n) / RATE_HZ)
        parts.append(tone + 0.003 * rng.standard_normal(n))
    x = np.concatenate(parts).astype(np.float32)
    return [x[i : i + 320] for i in range(0, x.size, 320)]


def test_one_burst_is_one_utterance_with_its_times():
    s = EndpointSettings()
    us = list(utterances(_stream([(1.0, 0), (0.6, 0.3), (1.0, 0)]), s))
    assert len(us) == 1
    u = us[0]
    assert abs(u.start_s - (1.0 - s.pre_roll_ms / 1000)) < FRAME_TOL_S  # pre-roll kept for Eq 13
    assert abs(u.speech_end_s - 1.6) < FRAME_TOL_S
    assert abs(u.emitted_s - u.speech_end_s - s.hangover_ms / 1000) < FRAME_TOL_S


def test_gap_shorter_than_hangover_keeps_one_utterance_longer_splits():
    s = EndpointSettings(hangover_ms=200)
    joined = list(utterances(_stream([(0.5, 0), (0.3, 0.3), (0.12, 0), (0.3, 0.3), (0.5, 0)]), s))
    split = list(utterances(_stream([(0.5, 0), (0.3, 0.3), (0.5, 0), (0.3, 0.3), (0.5, 0)]), s))
    assert len(joined) == 1 and len(split) == 2


def test_clicks_shorter_than_min_speech_are_dropped():
    s = EndpointSettings(min_speech_ms=150)
    assert list(utterances(_stream([(0.5, 0), (0.05, 0.5), (0.5, 0)]), s)) == []


def test_open_utterance_is_flushed_at_end_of_stream():
    us = list(utterances(_stream([(0.5, 0), (0.5, 0.3)]), EndpointSettings()))
    assert len(us) == 1


def test_long_sound_is_cut_at_max_utterance():
    s = EndpointSettings(max_utterance_s=1.0)
    us = list(utterances(_stream([(0.5, 0), (2.5, 0.3), (0.5, 0)]), s))
    assert len(us) >= 2
    assert all(u.samples.size <= (s.max_utterance_s + s.pre_roll_ms / 1000) * RATE_HZ + 320 for u in us)
