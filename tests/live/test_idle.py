"""Idle life on a hand-made mode map: blinks at the habit's rate and shape, behaviours on demand."""

from __future__ import annotations

import numpy as np
import pytest

from hierface.errors import HierfaceError
from hierface.live.idle import BlinkHabit, IdleLife
from hierface.synthesis.keyframes import ModeMap, ModeRef

SDS = {"face": np.ones(4), "left_eye": np.array([2.0, 1.0]), "right_eye": np.array([0.5, 1.0]),
       "mouth": np.ones(3)}
MODES = ModeMap(eye_close={"left": ModeRef("left_eye", 0, -1.0), "right": ModeRef("right_eye", 1)})


def _run(idle: IdleLife, n: int) -> dict[str, np.ndarray]:
    frames = [idle.next() for _ in range(n)]
    return {k: np.array([f[k] for f in frames]) for k in frames[0]}


def test_a_triggered_blink_closes_both_eyes_with_the_habit_timing():
    habit = BlinkHabit(interval_s=1e9, onset=3, offset=7, magnitude=2.5)
    idle = IdleLife(SDS, MODES, habit=habit, fps=25, exclude=("mouth",))
    idle.next()
    idle.trigger("blink")
    out = _run(idle, 30)
    assert "mouth" not in out  # the speech node is left alone
    left = -out["left_eye"][:, 0] / SDS["left_eye"][0]  # closure in s.d. (the mode's sign is -1)
    right = out["right_eye"][:, 1] / SDS["right_eye"][1]
    np.testing.assert_allclose(left, right, atol=1e-9)
    peak = int(np.argmax(left))
    assert left[peak] == pytest.approx(2.5, rel=0.05)
    assert 2 <= peak <= 4  # onset 3 frames
    assert np.all(left[peak + 9:] == 0)  # offset 7 frames: open again
    assert np.all(out["face"] == 0) and np.all(out["left_eye"][:, 1] == 0)


def test_random_blinks_come_at_the_speakers_rate():
    habit = BlinkHabit(interval_s=3.0)
    idle = IdleLife(SDS, MODES, habit=habit, fps=25, seed=7, exclude=("mouth",))
    closed = _run(idle, 25 * 600)["right_eye"][:, 1] > 1.0
    onsets = int(np.sum(closed[1:] & ~closed[:-1]))
    assert 150 <= onsets <= 250  # 600 s / 3 s = 200 expected
    assert max(len(b) for b in idle._buf.values()) < 50  # only the next blink is buffered


def test_unknown_or_impossible_behaviours_are_refused():
    idle = IdleLife(SDS, MODES, fps=25)
    with pytest.raises(HierfaceError, match="unknown behaviour"):
        idle.trigger("yawn")
    with pytest.raises(HierfaceError, match="cannot smile"):
        idle.trigger("smile")  # no smile mode in this map


def test_habit_from_a_blink_summary():
    h = BlinkHabit.from_summary({"per_minute": 12.0, "median_onset": 4, "median_offset": 8, "median_magnitude": 3.5},
                                fps=50)
    assert h == BlinkHabit(interval_s=5.0, onset=2.0, offset=4.0, magnitude=3.5)
    assert BlinkHabit.from_summary({"per_minute": None}, fps=25) == BlinkHabit()
