"""One live stream: audio chunks in, stamped JPEG frames out, on the audio's own clock.

A :class:`LiveSession` owns one worker thread. Audio (float samples at 16 kHz) goes through
:class:`~hierface.live.features.StreamingSpeech` and a
:class:`~hierface.live.window.StreamingWindow`; every ``50 / fps`` speech-parameter rows make one
output frame (their mean: the 25 fps frame's centre, as :mod:`hierface.synthesis.interpolate`
resamples), to which :class:`~hierface.live.idle.IdleLife` adds blinks and behaviours. The
frames that are due are reconstructed in small batches (up to ``batch``, :data:`~hierface.live.LIVE_BATCH`
by default: a float32 product of four rows costs BLAS ~2.3x one row's, docs/live.md "Batches"), pasted
on the training video's background, JPEG-encoded and handed to ``on_frame``. By default (``hold_ms=0``)
no frame waits for a batch: a batch is whatever is due when the worker gets to it, so a stream that
keeps up renders each frame as soon as it is due and one that fell behind (a busy host, audio sent
faster than real time) catches up B frames at a time. With ``hold_ms`` > 0 (``None``: ``batch - 1``
frame periods plus :data:`HOLD_SLACK_S`, the time the batch's other frames need to arrive at real-time
pace) the oldest due frame waits up to that long for the rest of its batch: less CPU per frame at
that cost in latency. The batching changes neither the frames (the same up to float32 rounding: BLAS
blocks its products by batch size), their order, their stamps nor the mouth parameters.

Frame ``i`` is stamped with time ``i / fps`` on the audio clock: the time, in the stream's own
audio, where the frame begins. Nothing depends on wall-clock time, so audio and video cannot
drift apart; a client plays the audio ``lookahead`` (plus its own buffer) late and shows each
frame when its audio plays.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np

from hierface.errors import HierfaceError
from hierface.live import LIVE_BATCH, MAX_BATCH, MAX_HOLD_MS
from hierface.live.features import StreamingSpeech
from hierface.live.idle import IdleLife
from hierface.live.window import StreamingWindow, stream_mfcc

log = logging.getLogger(__name__)

PARAM_RATE = 50
HOLD_SLACK_S = 0.020  # beyond the batch's frame periods: half a 25 fps period, for audio that arrives late


@dataclass
class LiveFrame:
    """One output frame: index, its start on the audio clock (s), JPEG bytes, compositing + encoding time (s)."""

    index: int
    time_s: float
    jpeg: bytes
    render_s: float = 0.0
    rows: np.ndarray | None = None  # the speech node's 50 Hz rows this frame shows


@dataclass
class SessionOptions:
    """Choices of one session (defaults: the model's best live method, 120 ms lookahead, 25 fps)."""

    method: str | None = None
    lookahead_ms: float | None = None
    fps: int = 25
    quality: int = 80
    seed: int = 0
    background: str = "corpus"
    record: bool = False  # keep every 50 Hz mouth row in ``mouth_rows``
    params: bool = False  # the client wants each frame's mouth rows too
    batch: int = LIVE_BATCH  # at most this many due frames reconstructed together (1: each frame alone)
    hold_ms: float | None = 0.0  # how long a due frame may wait for its batch (None: the batch's own periods)


class LiveSession:
    """A running stream for one client (see the module docs).

    Parameters
    ----------
    live : :class:`~hierface.live.engine.LiveModel`
    options : :class:`SessionOptions`
    on_frame : called (in the worker thread) with each :class:`LiveFrame`
    on_done : called once when the worker ends, with the exception that ended it or None
    """

    def __init__(self, live, options: SessionOptions, *, on_frame, on_done=None) -> None:
        from hierface.render.renderer import VIDEO_CHROMA_STEP, make_renderer
        from hierface.synthesis.keyframes import load_keyframes

        if options.fps not in (25, 50):
            raise HierfaceError(f"fps must be 25 or 50, got {options.fps}")
        if not 10 <= int(options.quality) <= 100:
            raise HierfaceError(f"quality must be 10..100, got {options.quality}")
        if not 1 <= int(options.batch) <= MAX_BATCH:
            raise HierfaceError(f"batch must be 1..{MAX_BATCH}, got {options.batch}")
        if options.hold_ms is not None and not 0 <= float(options.hold_ms) <= MAX_HOLD_MS:
            raise HierfaceError(f"batch hold must be 0..{MAX_HOLD_MS:.0f} ms, got {options.hold_ms}")
        self.live = live
        self.options = options
        self.method = live.method(options.method)
        self.predictor = live.predictor(self.method)
        self.lookahead = live.lookahead_frames(self.method, options.lookahead_ms)
        self.fps = int(options.fps)
        self.rows_per_frame = PARAM_RATE // self.fps
        self.batch = int(options.batch)
        # how long the oldest due frame may wait for the rest of its batch (s)
        if self.batch == 1:
            self.hold_s = 0.0
        elif options.hold_ms is None:
            self.hold_s = (self.batch - 1) / self.fps + HOLD_SLACK_S
        else:
            self.hold_s = float(options.hold_ms) / 1000.0
        self.speech = StreamingSpeech(live.synth.speech_model, live.prior_mean, prior_var=live.prior_var,
                                      n_mfcc=stream_mfcc(self.predictor))
        self.window = StreamingWindow(self.predictor, lookahead=self.lookahead)
        script = load_keyframes(live.keyframes_path) if live.keyframes_path is not None else None
        self.idle = IdleLife(live.sds, live.mode_map, limits=live.limits, habit=live.habit, fps=self.fps,
                             seed=options.seed, keyframes=script, exclude=(live.node,)) \
            if live.mode_map is not None else None
        # the chroma at the frame's resolution only (JPEG keeps it at half resolution, 4:2:0, like the videos)
        self.renderer = make_renderer(live.model, fps=self.fps, background=options.background,
                                      background_mode="pingpong", lut_smoothing=False, chroma_step=VIDEO_CHROMA_STEP)
        self.on_frame = on_frame
        self.on_done = on_done
        self.inbox: queue.Queue = queue.Queue()
        self.samples_in = 0
        self.frames_out = 0
        self.mouth_rows: list[np.ndarray] = []
        self.batch_sizes: collections.Counter = collections.Counter()  # batch size -> batches reconstructed
        self._pending: list[np.ndarray] = []
        self._groups: collections.deque = collections.deque()  # rows of the frames being rendered
        self._closed = threading.Event()
        self.thread = threading.Thread(target=self._run, name="hierface-live", daemon=True)
        self.first_audio: float | None = None

    # ------------------------------------------------------------------ client side
    @property
    def lookahead_s(self) -> float:
        return self.lookahead / PARAM_RATE

    @property
    def audio_s(self) -> float:
        """Seconds of audio received."""
        return self.samples_in / self.live.synth.speech_model.sample_rate

    @property
    def lag_s(self) -> float:
        """How far the frames made trail real time, beyond the lookahead (s): the audio received or the
        wall-clock time since the first audio, whichever is less (a client sending faster than real time
        is not a server falling behind)."""
        if self.first_audio is None:
            return 0.0
        clock = min(self.audio_s, time.monotonic() - self.first_audio)
        return max(0.0, clock - self.lookahead_s - self.frames_out / self.fps)

    def start(self) -> "LiveSession":
        self.thread.start()
        return self

    def feed(self, samples: np.ndarray) -> None:
        """Queue mono float samples at the speech model's rate (16 kHz)."""
        now = time.monotonic()
        if self.first_audio is None:
            self.first_audio = now
        self.samples_in += len(samples)
        self.inbox.put(("audio", (samples, now)))

    def behaviour(self, name: str) -> None:
        """Queue a behaviour (checked now: an unknown name raises HierfaceError)."""
        from hierface.live.idle import BEHAVIOUR_NAMES

        if self.idle is None:
            raise HierfaceError("this model has no semantic modes for behaviours (see `hierface modes --describe`)")
        if name not in BEHAVIOUR_NAMES:
            raise HierfaceError(f"unknown behaviour {name!r}; choose from {', '.join(BEHAVIOUR_NAMES)}")
        if name not in self.live.behaviours:
            raise HierfaceError(f"this model has no mode for {name.replace('_', ' ')} (it can: "
                                f"{', '.join(self.live.behaviours) or 'none'})")
        self.inbox.put(("behaviour", name))

    def end(self) -> None:
        """The stream is over: the last frames are flushed and the worker stops."""
        self.inbox.put(("end", None))

    def close(self, timeout: float = 5.0) -> None:
        """Stop now, dropping what is queued (a client went away); frees everything."""
        self._closed.set()
        self.inbox.put(("close", None))
        if self.thread.is_alive() and threading.current_thread() is not self.thread:
            self.thread.join(timeout)

    # ------------------------------------------------------------------ worker
    def _frames_from(self, rows: np.ndarray, *, final: bool = False):
        if rows.size:
            if self.options.record:
                self.mouth_rows.extend(rows)
            self._pending.extend(rows)
        r = self.rows_per_frame
        while len(self._pending) >= r or (final and self._pending):
            group, self._pending = self._pending[:r], self._pending[r:]
            self._groups.append(np.asarray(group))
            yield np.mean(group, axis=0)

    def _frame_params(self, mouth: np.ndarray) -> dict[str, np.ndarray]:
        params = self.idle.next() if self.idle is not None else {}
        params[self.live.node] = mouth
        return params

    def _handle(self, kind: str, value) -> tuple[list[dict[str, np.ndarray]], bool]:
        """One inbox message: the frames' ``{node: c}`` it makes due (oldest first) and whether it ends
        the stream. Messages are handled in the order they came, whatever the batching, so a behaviour
        starts on the same frame as it would unbatched."""
        if kind == "close":
            return [], True
        if kind == "behaviour":
            try:
                self.idle.trigger(value)
            except HierfaceError as exc:
                log.warning("%s", exc)
            return [], False
        if kind == "audio":
            out = self.window.push(self.speech.push(value[0]))
            final = False
        else:  # end
            rest = self.speech.flush()
            parts = [p for p in (self.window.push(rest), self.window.flush()) if p.size]
            out = np.concatenate(parts) if parts else np.zeros((0, 0))
            final = True
        return [self._frame_params(mouth) for mouth in self._frames_from(out, final=final)], final

    def _composite(self, i: int, rec) -> np.ndarray:
        r = self.renderer
        if r.background is None:
            return r.composite(rec, r.plain, None).image
        bgf = r.background[int(np.floor(i * r.background_fps / r.fps + 1e-9))]
        if bgf.landmarks is None:
            return r.composite(rec, np.asarray(bgf.image), None).image
        return r.composite(rec, bgf.image, bgf.landmarks, index=bgf.index).image

    def _run(self) -> None:
        error = None
        try:
            self._serve()
        except Exception as exc:  # reported to the client by on_done
            log.exception("live session failed")
            error = exc
        finally:
            self.renderer = None  # drop the background frames now
            if self.on_done is not None:
                self.on_done(error)

    def _serve(self) -> None:
        """The worker's loop: messages in; due frames reconstructed in batches of up to ``batch``, each
        batch as soon as it is full, or when its oldest frame has waited ``hold_s``, or at the end."""
        steps = self.renderer.rec.steps()
        due: list[dict[str, np.ndarray]] = []  # frames' parameters not yet reconstructed, oldest first
        due_at: list[float] = []  # when each became due (its audio's arrival, monotonic s)
        while not self._closed.is_set():
            if not due:
                kind, value = self.inbox.get()
            else:
                wait = due_at[0] + self.hold_s - time.monotonic()
                try:
                    kind, value = self.inbox.get(timeout=wait) if wait > 0 else self.inbox.get_nowait()
                except queue.Empty:
                    kind = None  # the oldest frame has waited long enough
            if kind == "close":
                return
            final = False
            if kind is not None:
                made, final = self._handle(kind, value)
                due.extend(made)
                due_at.extend([value[1] if kind == "audio" else time.monotonic()] * len(made))
            while len(due) >= self.batch or (due and (kind is None or final)):
                batch, due, due_at = due[:self.batch], due[self.batch:], due_at[self.batch:]
                self.batch_sizes[len(batch)] += 1
                if not self._emit(steps.push(batch)):
                    return
            if final:
                self._emit(steps.flush())
                return

    def _emit(self, recs) -> bool:
        """Composite, JPEG-encode and hand on reconstructed frames, in order; False once the session is closed."""
        q = [int(cv2.IMWRITE_JPEG_QUALITY), int(self.options.quality)]
        for rec in recs:
            i = self.frames_out
            t = time.perf_counter()
            img = self._composite(i, rec)
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), q)
            if not ok:
                raise HierfaceError("JPEG encoding failed")
            now = time.perf_counter()
            self.frames_out = i + 1
            if self._closed.is_set():
                return False
            rows = self._groups.popleft() if self._groups else None
            self.on_frame(LiveFrame(i, i / self.fps, buf.tobytes(), now - t, rows))
        return True
