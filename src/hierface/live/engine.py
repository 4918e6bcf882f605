"""What every live session shares, loaded once: the model, its speech stage, the causal-CMN prior,
the semantic modes and the speaker's blinking."""

from __future__ import annotations

import logging
import os
import time

import numpy as np

from hierface.errors import HierfaceError
from hierface.live.idle import BlinkHabit
from hierface.live.window import WindowPredictor, check_lookahead, default_method, window_predictor

log = logging.getLogger(__name__)


class LiveModel:
    """A trained model ready for live sessions (read-only: nothing is written into the model folder).

    Parameters
    ----------
    model_dir : model folder (from ``hierface train``) with a speech stage
    keyframes : optional keyframe file played at the start of every session
    corpus : the training corpus, if it has moved (for the CMN prior, the modes and the background)
    idle : find the semantic modes and the speaker's blinks (off: no automatic blinks or behaviours)

    Attributes
    ----------
    model, synth : the :class:`~hierface.hierarchy.model.HierarchicalModel` and its speech stage
    node : the speech-driven node
    prior_mean, prior_var : mean and variance of the training audio's raw MFCC vectors (None when the
        corpus is missing), the start of the causal normalisation; as many cepstra as the widest
        stream needs (the trajectory regressor's ``input_mfcc`` when it reads cepstra)
    mode_map, limits, habit : semantic modes, data limits and blinking (None / () when unknown)
    load_seconds : time taken to load
    """

    def __init__(self, model_dir: str | os.PathLike, *, keyframes: str | os.PathLike | None = None,
                 corpus: str | os.PathLike | None = None, idle: bool = True) -> None:
        from hierface.hierarchy.model import HierarchicalModel
        from hierface.live.features import check_streamable
        from hierface.synthesis.keyframes import load_keyframes
        from hierface.synthesis.stage import load_speech_stage

        t0 = time.perf_counter()
        self.model = HierarchicalModel.load(model_dir)
        self.synth = load_speech_stage(self.model)
        check_streamable(self.synth.speech_model.frontend)
        self.node = self.synth.node
        self.sds = {n: np.asarray(self.model.node_model(n).appearance.std_, np.float64) for n in self.model.node_names}
        self.corpus = corpus
        self.keyframes_path = keyframes
        if keyframes is not None:
            load_keyframes(keyframes)  # check it now: a bad file is an error at start-up, not per session
        self.prior_mean, self.prior_var = self._prior_stats()
        self.mode_map, self.limits, self.habit = None, (), None
        self.behaviours: tuple[str, ...] = ()
        if idle:
            self._idle_resources()
            self.behaviours = self._working_behaviours()
            if "blink" not in self.behaviours and self.habit is not None:
                log.warning("this model has no eye-closure mode: no automatic blinks")
                self.habit = None
        self._warm_up()
        self.load_seconds = time.perf_counter() - t0

    def _warm_up(self) -> None:
        """Render two frames once (:meth:`Renderer.warm_up`), so the compiled kernels are ready before a
        stream's first frame (they load on first use)."""
        from hierface.render.renderer import VIDEO_CHROMA_STEP, make_renderer

        make_renderer(self.model, fps=25, background=None, lut_smoothing=False, chroma_step=VIDEO_CHROMA_STEP).warm_up()

    def _prior_stats(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        from hierface.errors import CorpusError
        from hierface.live.features import training_mfcc_stats
        from hierface.synthesis.stage import model_corpus

        try:
            c = model_corpus(self.model, self.corpus)
            sigs = [c.observation_audio(o.name) for o in c.observations]
            return training_mfcc_stats(self._widest_stream_model(), sigs, sample_rate=c.audio_sample_rate)
        except (CorpusError, OSError) as exc:
            log.warning("no training audio for the live CMN prior (%s); the running mean starts from the first "
                        "frame", exc)
            return None, None

    def _widest_stream_model(self):
        """The speech model, or its front end with the regressor's cepstra when it reads more of them."""
        from hierface.synthesis.pipeline import feature_model

        sm = self.synth.speech_model
        n = int(getattr(self.synth.synths["regress"], "input_mfcc", 0)) if "regress" in self.synth.methods else 0
        wide = feature_model(sm, n) if n > sm.n_mfcc else None
        return sm if wide is None else wide

    def _idle_resources(self) -> None:
        from hierface.evaluation.subfacial import analyse_blinks
        from hierface.hierarchy.semantics import ensure_semantics
        from hierface.synthesis.animate import data_limits

        try:
            sem = ensure_semantics(self.model, save=False, corpus=self.corpus)
            self.mode_map = sem.mode_map(include_weak=True)
            self.limits = tuple(data_limits(self.model, self.mode_map))
        except HierfaceError as exc:
            log.warning("no semantic modes (%s): no blinks or behaviours", exc)
            return
        try:
            res = analyse_blinks(self.model, semantics=sem, corpus=self.corpus)
            eyes = [e for e in ("left", "right") if res.summary.get(e, {}).get("count")]
            if eyes:
                self.habit = BlinkHabit.from_summary(res.summary[eyes[0]], fps=res.fps)
            else:
                self.habit = BlinkHabit()
                log.warning("no blinks found in the training video; blinking every %.0f s", self.habit.interval_s)
        except HierfaceError as exc:
            log.warning("no blink analysis (%s): the default blink habit is used", exc)
            self.habit = BlinkHabit()

    def _working_behaviours(self) -> tuple[str, ...]:
        """The behaviours this model's modes can show (tried once on a scratch :class:`IdleLife`)."""
        from hierface.live.idle import BEHAVIOUR_NAMES, IdleLife

        if self.mode_map is None:
            return ()
        ok = []
        for name in BEHAVIOUR_NAMES:
            try:
                IdleLife(self.sds, self.mode_map, limits=self.limits, exclude=(self.node,)).trigger(name)
                ok.append(name)
            except HierfaceError:
                pass
        return tuple(ok)

    @property
    def fps(self) -> float:
        return float(self.model.manifest.get("corpus", {}).get("fps", 25) or 25)

    def predictor(self, method: str | None = None) -> WindowPredictor:
        """The window predictor of ``method`` (default: regress, else sam)."""
        return window_predictor(self.synth, method or default_method(self.synth))

    def method(self, method: str | None = None) -> str:
        return method or default_method(self.synth)

    def lookahead_frames(self, method: str | None, lookahead_ms: float | None) -> int:
        """The lookahead in 50 Hz frames for ``lookahead_ms`` (None: the default, at most 120 ms)."""
        pred = self.predictor(method)
        if lookahead_ms is None:
            return check_lookahead(pred, min(pred.future, 6))
        if not np.isfinite(lookahead_ms) or lookahead_ms < 0 or lookahead_ms > 2000:
            raise HierfaceError(f"lookahead_ms must be 0..2000, got {lookahead_ms}")
        return check_lookahead(pred, int(round(lookahead_ms / 20.0)))
