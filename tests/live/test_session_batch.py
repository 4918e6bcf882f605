"""Live frames reconstructed in small batches: the same frames, in order, with the same stamps and mouths
as one frame at a time; by default no frame waits for a batch (batches form from a backlog), and with a
hold a frame waits for its batch only as long as asked."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from hierface.errors import HierfaceError
from hierface.live.session import HOLD_SLACK_S, LiveSession, SessionOptions


def _stream(live_model, samples, *, batch, chunk=333, sizes=None, hold_ms=None, backlog=False):
    """Feed ``samples`` (all at once, as fast as they go; with ``backlog``, before the worker starts) to a
    session; its frames and mouth rows."""
    frames, done = [], threading.Event()
    session = LiveSession(live_model, SessionOptions(batch=batch, record=True, hold_ms=hold_ms),
                          on_frame=frames.append, on_done=lambda error: done.set())
    if sizes is not None:  # record the batch sizes the session reconstructs
        push = session.renderer.rec.steps

        def steps():
            s = push()
            original = s.push
            s.push = lambda batch, *a, **k: (sizes.append(len(batch)), original(batch, *a, **k))[1]
            return s
        session.renderer.rec.steps = steps
    if not backlog:
        session.start()
    for i in range(0, len(samples), chunk):
        session.feed(samples[i:i + chunk])
    session.end()
    if backlog:
        session.start()
    assert done.wait(120)
    return frames, np.asarray(session.mouth_rows)


def _image(frame):
    return cv2.imdecode(np.frombuffer(frame.jpeg, np.uint8), cv2.IMREAD_COLOR).astype(np.int16)


def test_batched_frames_equal_the_unbatched_ones(live_model, speech_clip):
    _, audio = speech_clip
    one, rows_one = _stream(live_model, audio, batch=1)
    sizes: list[int] = []
    three, rows_three = _stream(live_model, audio, batch=3, sizes=sizes)
    assert max(sizes) == 3 and sum(sizes) == len(three)  # batches were made, none larger than asked
    n = len(one)
    assert n == len(three) == (round(len(audio) / 320) + 1) // 2
    assert [f.index for f in three] == list(range(n))  # none dropped or reordered
    assert [f.time_s for f in three] == [f.time_s for f in one] == [i / 25 for i in range(n)]
    np.testing.assert_array_equal(rows_three, rows_one)  # the mouth parameters, bit for bit
    for a, b in zip(one, three):
        np.testing.assert_array_equal(a.rows, b.rows)
    # the frames: the same up to float32 rounding (BLAS blocks its products by batch size), which can move
    # a pixel by one grey level and, through the JPEG's quantisation, a few of its neighbours
    diffs = np.array([np.abs(_image(a) - _image(b)).max() for a, b in zip(one, three)])
    same = sum(a.jpeg == b.jpeg for a, b in zip(one, three))
    assert same >= n // 2, f"only {same} of {n} JPEG frames are byte-identical"
    assert diffs.max() <= 8, diffs.max()
    mean_diff = np.mean([np.abs(_image(a) - _image(b)).mean() for a, b in zip(one, three)])
    assert mean_diff < 0.01


def test_by_default_batches_form_from_a_backlog_and_equal_the_unbatched_frames(live_model, speech_clip):
    _, audio = speech_clip
    one, rows_one = _stream(live_model, audio, batch=1, backlog=True)
    sizes: list[int] = []
    four, rows_four = _stream(live_model, audio, batch=4, hold_ms=0.0, sizes=sizes, backlog=True)
    assert sum(sizes) == len(four) == len(one)
    assert sizes.count(4) >= len(four) // 4 - 1  # the whole clip was waiting: full batches
    np.testing.assert_array_equal(rows_four, rows_one)
    assert [f.index for f in four] == list(range(len(one)))


def test_by_default_a_frame_that_is_due_goes_out_without_waiting_for_a_batch(live_model, speech_clip):
    _, audio = speech_clip
    got, arrived = [], threading.Event()
    session = LiveSession(live_model, SessionOptions(batch=4),
                          on_frame=lambda f: (got.append((f.index, time.monotonic())), arrived.set())).start()
    assert session.batch == 4 and session.hold_s == 0.0
    try:
        session.feed(audio[:(2 + session.lookahead) * 320])  # enough for the first frame only
        assert arrived.wait(30) and [i for i, _ in got] == [0]
    finally:
        session.close()


def test_a_frame_waits_for_its_batch_no_longer_than_the_batch_needs(live_model, speech_clip):
    _, audio = speech_clip
    got, arrived = [], threading.Event()

    def on_frame(frame):
        got.append((frame.index, time.monotonic()))
        arrived.set()

    session = LiveSession(live_model, SessionOptions(batch=4, hold_ms=None), on_frame=on_frame).start()
    assert session.hold_s == pytest.approx(3 / 25 + HOLD_SLACK_S)
    try:
        # enough audio for the first frame (its 2 speech frames + the lookahead), then nothing more
        need = (2 + session.lookahead) * 320
        t0 = time.monotonic()
        session.feed(audio[:need])
        assert arrived.wait(30), "the frame never came without more audio"
        assert [i for i, _ in got] == [0]
        assert got[0][1] - t0 >= session.hold_s - 0.005  # it was held for the rest of its batch
    finally:
        session.close()


def test_batch_one_sends_each_frame_as_soon_as_it_is_due(live_model, speech_clip):
    _, audio = speech_clip
    got, arrived = [], threading.Event()
    session = LiveSession(live_model, SessionOptions(batch=1),
                          on_frame=lambda f: (got.append(f.index), arrived.set())).start()
    assert session.hold_s == 0.0
    try:
        session.feed(audio[:(2 + session.lookahead) * 320])
        assert arrived.wait(30) and got == [0]
    finally:
        session.close()


@pytest.mark.parametrize("batch", [0, 17])
def test_a_batch_out_of_range_is_refused(live_model, batch):
    with pytest.raises(HierfaceError, match="batch must be 1..16"):
        LiveSession(live_model, SessionOptions(batch=batch), on_frame=lambda f: None)


@pytest.mark.parametrize("hold_ms", [-1.0, 1001.0])
def test_a_hold_out_of_range_is_refused(live_model, hold_ms):
    with pytest.raises(HierfaceError, match="batch hold must be 0..1000 ms"):
        LiveSession(live_model, SessionOptions(batch=4, hold_ms=hold_ms), on_frame=lambda f: None)
