"""Cutting long recordings into utterance observations (hierface.corpus.split)."""

from __future__ import annotations

import numpy as np
import pytest

from hierface.corpus.alignment import AlignedWord
from hierface.corpus.split import (HOP_S, SplitOptions, parse_split, plan_split, speech_seconds, voice_activity,
                                   words_in)
from hierface.errors import CorpusError

RATE = 8000


def _bursts(spans: list[tuple[float, float]], total_s: float, *, seed: int = 0) -> np.ndarray:
    """Low noise with loud noise bursts ("speech") at ``spans`` (seconds)."""
    rng = np.random.default_rng(seed)
    x = 0.001 * rng.standard_normal(int(total_s * RATE))
    for a, b in spans:
        x[int(a * RATE):int(b * RATE)] += 0.2 * rng.standard_normal(int(b * RATE) - int(a * RATE))
    return x.astype(np.float32)


SPANS = [(1.0, 2.5), (3.5, 5.0), (6.2, 8.0), (9.0, 10.4), (11.5, 13.0), (14.0, 15.5), (16.5, 18.0), (19.0, 21.0),
         (22.0, 23.5)]


def test_voice_activity_finds_the_bursts():
    x = _bursts(SPANS, 25.0)
    v = voice_activity(x, RATE)
    t = np.arange(v.size) * HOP_S
    inside = np.zeros(v.size, bool)
    for a, b in SPANS:
        inside |= (t >= a) & (t < b - 0.03)
    assert v[inside].mean() > 0.97 and v[~inside & (t > 0.1)].mean() < 0.05
    assert speech_seconds(x, RATE) == pytest.approx(sum(b - a for a, b in SPANS), abs=0.3)


def test_auto_split_cuts_in_the_pauses_with_context():
    x = _bursts(SPANS, 25.0)
    segs = plan_split(x, RATE, duration_s=25.0)
    assert len(segs) == len(SPANS)
    for seg, (a, b) in zip(segs, SPANS):
        assert seg.start_s == pytest.approx(a - 0.3, abs=0.05) and seg.stop_s == pytest.approx(b + 0.3, abs=0.05)
    assert all(s1.stop_s <= s2.start_s for s1, s2 in zip(segs, segs[1:]))


def test_short_clips_stay_whole_and_none_keeps_one():
    x = _bursts(SPANS[:3], 9.0)
    assert [(s.start_s, s.stop_s) for s in plan_split(x, RATE, duration_s=9.0)] == [(0.0, 9.0)]
    long = _bursts(SPANS, 25.0)
    assert len(plan_split(long, RATE, duration_s=25.0, options=parse_split("none"))) == 1


def test_short_utterances_merge_and_long_ones_are_cut():
    spans = [(1.0, 1.3), (1.8, 3.0), (5.0, 17.0), (18.0, 19.5)]  # a 0.3-s blip, a 12-s run
    x = _bursts(spans, 25.0)
    segs = plan_split(x, RATE, duration_s=25.0, options=SplitOptions(max_s=6.0))
    lengths = [s.duration_s for s in segs]
    assert min(lengths) >= 0.8 and max(lengths) <= 6.0 + 0.41
    assert segs[0].start_s < 1.0 < 3.0 < segs[0].stop_s  # the blip joined its neighbour
    assert sum(1 for s in segs if s.start_s >= 4.5 and s.stop_s <= 17.5) >= 2


def test_fixed_length_split():
    x = _bursts(SPANS, 25.0)
    segs = plan_split(x, RATE, duration_s=25.0, options=parse_split("5"))
    assert segs[0].start_s == 0 and segs[-1].stop_s == 25.0
    assert all(3.7 <= s.duration_s <= 6.3 for s in segs[:-1])
    assert all(a.stop_s == b.start_s for a, b in zip(segs, segs[1:]))


@pytest.mark.parametrize("bad", ["often", "0", "nan", "-3", "1e9"])
def test_bad_split_values_are_one_line_errors(bad):
    with pytest.raises(CorpusError, match="--split"):
        parse_split(bad)


def test_words_attach_to_their_segment_shifted():
    words = [AlignedWord("sil", 0.0, 1.0), AlignedWord("bin", 1.0, 1.4), AlignedWord("blue", 1.4, 2.0),
             AlignedWord("set", 5.2, 5.6)]
    got = words_in(words, 0.8, 3.0)
    assert [w.word for w in got] == ["bin", "blue"]
    assert got[0].start_s == pytest.approx(0.2) and got[1].end_s == pytest.approx(1.2)
    assert [w.word for w in words_in(words, 5.0, 6.0)] == ["set"]
    assert words_in(None, 0, 1) is None
