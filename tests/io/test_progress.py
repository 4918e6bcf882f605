"""Progress reporting: tqdm on a terminal, a plain line every half minute in a log."""

from __future__ import annotations

import io

import pytest

from hierface.progress import PROGRESS_LINE_S, LineProgress, progress_bar, stream_is_terminal


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class FakeTerminal(io.StringIO):
    def isatty(self):
        return True


def test_lines_come_at_most_every_interval_and_once_at_the_end():
    out, clock = io.StringIO(), FakeClock()
    bar = LineProgress(total=100, desc="frames", unit="frame", stream=out, every_s=30, clock=clock)
    for _ in range(100):
        clock.t += 1.0  # one frame a second: 100 s in all
        bar.update(1)
    bar.close()
    lines = out.getvalue().splitlines()
    assert lines == ["frames: 30/100 frame (1.0 frame/s)", "frames: 60/100 frame (1.0 frame/s)",
                     "frames: 90/100 frame (1.0 frame/s)", "frames: 100/100 frame (1.0 frame/s)"]
    assert "\r" not in out.getvalue()


def test_close_does_not_repeat_a_line_just_written_and_closes_once():
    out, clock = io.StringIO(), FakeClock()
    bar = LineProgress(total=2, desc="x", stream=out, every_s=10, clock=clock)
    clock.t = 10
    bar.update(2)
    bar.close()
    bar.close()
    assert out.getvalue().splitlines() == ["x: 2/2 it (0.2 it/s)"]


def test_wrapping_an_iterable_passes_items_through_and_reports_its_length():
    out = io.StringIO()
    items = list(progress_bar(range(5), desc="encoding mouth", stream=out))
    assert items == [0, 1, 2, 3, 4]
    lines = out.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("encoding mouth: 5/5 frame")  # under 30 s: the last only


def test_disabled_writes_nothing_but_still_passes_items():
    out = io.StringIO()
    assert list(progress_bar(iter("abc"), enabled=False, stream=out)) == ["a", "b", "c"]
    bar = progress_bar(total=3, enabled=False, stream=out)
    bar.update(3)
    bar.close()
    assert out.getvalue() == ""


def test_a_terminal_gets_tqdm_and_a_file_gets_lines():
    from tqdm import tqdm

    bar = progress_bar(total=3, stream=FakeTerminal())
    try:
        assert isinstance(bar, tqdm)
    finally:
        bar.close()
    assert isinstance(progress_bar(total=3, stream=io.StringIO()), LineProgress)
    assert not stream_is_terminal(None)


def test_a_closed_stream_does_not_stop_the_work():
    out = io.StringIO()
    bar = LineProgress(total=3, stream=out, every_s=0)
    out.close()
    for _ in range(3):
        bar.update(1)  # writing fails: reporting stops, the work goes on
    bar.close()
    assert bar.n == 3


def test_without_a_total_the_count_stands_alone():
    out = io.StringIO()
    with LineProgress(desc="DSM tracking", unit="frame", stream=out) as bar:
        bar.update(7)
    assert out.getvalue().startswith("DSM tracking: 7 frame")


def test_iterating_a_bar_made_without_an_iterable_is_a_clear_error():
    with pytest.raises(TypeError, match="without an iterable"):
        list(LineProgress(total=1))


def test_the_package_reports_progress_to_a_log_without_carriage_returns(capsys):
    # the corpus builder's and the hierarchy's reporters, as a command run with `> log 2>&1` sees them
    from hierface.corpus.build import _progress as corpus_progress
    from hierface.hierarchy.build import _progress as hierarchy_progress

    with corpus_progress(4, "landmarks", True) as bar:
        bar.update(4)
    list(hierarchy_progress(range(3), total=3, desc="textures", enabled=True))
    err = capsys.readouterr().err
    assert "\r" not in err
    assert err.splitlines()[0].startswith("landmarks: 4/4 frame")
    assert err.splitlines()[1].startswith("textures: 3/3 frame")
    assert PROGRESS_LINE_S == 30.0
