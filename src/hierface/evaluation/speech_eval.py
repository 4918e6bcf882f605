"""Objective evaluation of visual speech synthesis (thesis Ch. 11).

Protocol (11.1): observations are held out (leave-one-out, or N folds by
observation for corpora of many short clips such as GRID), the speech
synthesisers are trained on the rest, the held-out speech drives the
speech node, and the synthesised parameters are compared with the held-out
frames' own encoded parameters (the ground truth). The hierarchical
appearance model itself is trained once on the whole corpus — it is the
representation both sides are measured in, as in the thesis.

For each held-out observation and method the errors are computed at the
video rate (synthesised 50 Hz tracks are averaged to 25 fps):

* ``rms_luminance`` — RMS of the node's shape-free luminance (0-255);
* ``rms_shape_px`` — RMS point error of the node's landmarks (pixels, model frame);
* ``rms_shape_rel`` — the same divided by the mean mouth width;
* ``rms_b_l``, ``rms_b_x``, ``rms_c`` — parameter RMS (luminance PCA, shape PCA, appearance);
* ``mouth_open_corr`` — correlation of inner-lip height, synthetic vs true;
* ``av_offset_frames`` — the lag maximising that correlation (0 = in sync).

Methods: ``hmcm`` and ``sam``; option variants (``hmcm_viterbi``,
``hmcm_pathlet3``, ``hmcm_hybrid``, ``hmcm_avg5`` = mean of the 5 best trellis
candidates, ``hmcm_smooth`` = fixed 2-frame Gaussian instead of the Sec. 8.3
filter, ``hmcm_avg5_smooth`` both); and baselines measured in the same run:
``mean_mouth`` (all parameters 0), ``nearest_frame`` (the training frame with
the nearest speech vector, no HMM), ``mismatched_audio`` (HMCM driven by the
speech of a *different* held-out observation, paired cyclically, cut or
tiled to length). GRID sentences share a template with similar timing, so
only the margin over ``mismatched_audio`` shows that the mouth follows the
speech it is given.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from hierface.evaluation import metrics as M
from hierface.models.interpolate import downsample_tracks
from hierface.speech.activity import SILENCE_WORDS, silent_frames  # noqa: F401 - re-exported
from hierface.synthesis.pipeline import PARAM_RATE, Observation, SpeechSynthesiser, build_training_set

log = logging.getLogger(__name__)

METRICS = ("rms_luminance", "rms_shape_px", "rms_shape_rel", "rms_b_l", "rms_b_x", "rms_c",
           "mouth_open_corr", "av_offset_frames", "opening_amplitude_ratio", "silence_opening_px",
           "lmd_px", "lmd_rel", "mode1_corr", "mode2_corr", "mode3_corr", "mode4_corr", "mode5_corr")
VARIANTS: dict[str, tuple[str, dict]] = {
    "regress": ("regress", {"output": "regress"}),
    "select": ("regress", {"output": "select"}),
    "hmcm": ("hmcm", {}),
    "sam": ("sam", {}),
    "hmcm_viterbi": ("hmcm", {"trellis": "viterbi"}),
    "hmcm_pathlet3": ("hmcm", {"pathlet": 3}),
    "hmcm_hybrid": ("hmcm", {"hybrid": True}),
    "hmcm_avg5": ("hmcm", {"average": 5}),
    "hmcm_smooth": ("hmcm", {"postprocess": "gaussian"}),
    "hmcm_avg5_smooth": ("hmcm", {"average": 5, "postprocess": "gaussian"}),
}
BASELINES = ("mean_mouth", "nearest_frame", "mismatched_audio")
MOUTH_LANDMARKS = tuple(range(48, 68))  # the 20 lip landmarks of the 68-point scheme


@dataclass
class NodeGeometry:
    """Decoding helpers for one node: parameters -> shapes, luminance, b_x, b_l, mouth opening."""

    node_model: object
    landmark_ids: tuple[int, ...]
    focus: tuple[int, ...] | None = None  # shape metrics on these landmarks only (e.g. the mouth of the face node)

    def __post_init__(self) -> None:
        ids = list(self.landmark_ids)
        self._n = len(ids)
        pos = {lm: i for i, lm in enumerate(ids)}
        self._keep = [pos[i] for i in self.focus if i in pos] if self.focus else list(range(self._n))
        self._mouth = [pos[i] for i in MOUTH_LANDMARKS if i in pos]
        self._top = [pos[i] for i in (61, 62, 63) if i in pos]
        self._bottom = [pos[i] for i in (67, 66, 65) if i in pos]
        self._corners = [pos.get(48), pos.get(54)]
        mean = np.asarray(self.node_model.mean_shape)
        self.mean_width = (float(np.linalg.norm(mean[self._corners[0]] - mean[self._corners[1]]))
                           if None not in self._corners else float(np.ptp(mean[:, 0])))

    def decode(self, C: np.ndarray) -> dict[str, np.ndarray]:
        """Every frame of ``(N, k)`` parameters at once: shapes, luminance (0-255), ``b_x``, ``b_l``, ``c``."""
        from hierface.models.texture import denormalise_texture

        nm = self.node_model
        C = np.atleast_2d(np.asarray(C, np.float64))
        app = nm.appearance
        shapes = app.decode_shape(C).reshape(len(C), -1, 2)[:, : self._n]
        lum = denormalise_texture(app.decode_texture(C), nm.glm.default_alpha, nm.glm.default_beta)
        return {"shape": shapes, "luminance": lum * 255.0, "b_x": app.decode(C)[0],
                "b_l": nm.luminance.project(lum), "c": C}

    def opening(self, shapes: np.ndarray) -> np.ndarray:
        if not self._top or len(self._top) != len(self._bottom):
            return np.full(len(shapes), np.nan)
        return np.linalg.norm(shapes[:, self._top] - shapes[:, self._bottom], axis=-1).mean(axis=1)


def observation_metrics(geom: NodeGeometry, truth: dict, pred: dict, *,
                        silent: np.ndarray | None = None) -> dict[str, float]:
    """Every metric of :data:`METRICS` for one observation (decoded ``truth`` and ``pred``, frame-aligned).

    ``silent``: boolean mask of the frames that are silence (for ``silence_opening_px``; NaN without one)."""
    open_t, open_p = geom.opening(truth["shape"]), geom.opening(pred["shape"])
    keep = geom._keep
    shape_px = M.shape_rms_px(pred["shape"][:, keep], truth["shape"][:, keep])
    mouth = geom._mouth or keep
    lmd = float(np.linalg.norm(pred["shape"][:, mouth] - truth["shape"][:, mouth], axis=-1).mean())
    sd_t = float(np.std(open_t)) if len(open_t) else float("nan")
    amplitude = float(np.std(open_p)) / sd_t if sd_t > 1e-9 else float("nan")
    if silent is not None and np.any(silent):
        silence = float(np.abs(open_p[silent] - open_t[silent]).mean())
    else:
        silence = float("nan")
    modes = {f"mode{j + 1}_corr": (M.correlation(pred["c"][:, j], truth["c"][:, j])
                                   if j < truth["c"].shape[1] else float("nan")) for j in range(5)}
    return {
        "rms_luminance": M.rms(pred["luminance"], truth["luminance"]),
        "rms_shape_px": shape_px,
        "rms_shape_rel": shape_px / geom.mean_width,
        "rms_b_l": M.rms(pred["b_l"], truth["b_l"]),
        "rms_b_x": M.rms(pred["b_x"], truth["b_x"]),
        "rms_c": M.rms(pred["c"], truth["c"]),
        "mouth_open_corr": M.correlation(open_p, open_t),
        "av_offset_frames": float(M.best_lag(open_p, open_t, max_lag=6)),
        "opening_amplitude_ratio": amplitude,
        "silence_opening_px": silence,
        "lmd_px": lmd,
        "lmd_rel": lmd / geom.mean_width,
        **modes,
    }


def corpus_silences(corpus) -> dict[str, np.ndarray]:
    """Silent-frame masks of the observations of ``corpus`` that have word alignments."""
    return {o.name: silent_frames(o.words, o.n_frames, fps=corpus.fps) for o in corpus.observations if o.words}


class NearestFrame:
    """Baseline: each input speech frame takes the appearance of the nearest training speech frame."""

    def __init__(self, synth: SpeechSynthesiser, train: Sequence[Observation]) -> None:
        from scipy.spatial import cKDTree

        data, _ = build_training_set(train, synth.speech_model, speech_deltas=synth.speech_deltas,
                                     delta_window=synth.delta_window)
        self._app = np.concatenate(data.appearance)
        self._tree = cKDTree(np.concatenate(data.speech))
        self._synth = synth

    def predict(self, audio: np.ndarray, rate: int, *, n_frames: int) -> np.ndarray:
        S = self._synth.speech_params(audio, rate, n_frames=n_frames)
        _, idx = self._tree.query(S)
        return self._app[idx]


def _fit_length(audio: np.ndarray, n: int) -> np.ndarray:
    if len(audio) >= n:
        return audio[:n]
    reps = int(np.ceil(n / max(len(audio), 1)))
    return np.tile(audio, reps)[:n]


@dataclass
class EvaluationResult:
    per_observation: dict[str, list[dict]] = field(default_factory=dict)  # method -> rows
    tracks: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # obs -> {"truth": c, method: c}
    timings: dict[str, float] = field(default_factory=dict)
    settings: dict = field(default_factory=dict)

    def add(self, method: str, name: str, values: dict) -> None:
        self.per_observation.setdefault(method, []).append({"observation": name, **values})

    def summary(self) -> dict:
        out = {}
        for method, rows in self.per_observation.items():
            out[method] = {k: M.summarise(r[k] for r in rows) for k in METRICS}
            out[method]["n_observations"] = len(rows)
        return out


def make_folds(names: Sequence[str], folds: str | int, *, seed: int = 0) -> list[list[str]]:
    """Test sets: ``"loo"`` (one observation each) or ``N`` folds of shuffled observations."""
    names = list(names)
    if folds == "loo":
        return [[n] for n in names]
    k = int(folds)
    if not 2 <= k <= len(names):
        raise ValueError(f"--folds must be 'loo' or between 2 and {len(names)}, got {folds}")
    order = np.random.default_rng(seed).permutation(len(names))
    return [[names[i] for i in order[j::k]] for j in range(k)]


def score_observations(geom: NodeGeometry, synth: SpeechSynthesiser, test: Sequence[Observation], *,
                       methods: Sequence[str], result: EvaluationResult, nearest: NearestFrame | None = None,
                       keep_tracks: int = 0, silences: dict[str, np.ndarray] | None = None,
                       mismatch_method: str = "hmcm") -> None:
    """Synthesise every held-out observation with every method and add its metrics to ``result``.

    ``silences``: per observation, its silent video frames (see :func:`corpus_silences`).
    ``mismatch_method``: the variant that ``mismatched_audio`` drives with another observation's speech."""
    silences = silences or {}
    t1 = time.perf_counter()
    for i, obs in enumerate(test):
        truth_c = np.nan_to_num(np.asarray(obs.appearance, np.float64))
        valid = np.isfinite(obs.appearance).all(axis=1)
        if valid.mean() < 0.8:
            log.info("skipping %s: %.0f%% of its frames have no face", obs.name, 100 * (1 - valid.mean()))
            continue
        n50 = int(round(len(truth_c) * PARAM_RATE / obs.fps))
        truth = geom.decode(truth_c[valid])
        preds: dict[str, np.ndarray] = {}
        audio_i = obs.signal()  # read once for all methods (a corpus observation's audio is read on demand)
        for m in methods:
            if m in VARIANTS:
                base_m, opts = VARIANTS[m]
                if base_m not in synth.synths:
                    continue
                c50 = synth.predict(audio_i, obs.audio_rate, method=base_m, n_frames=n50, **opts)
            elif m == "mean_mouth":
                c50 = np.zeros((n50, truth_c.shape[1]))
            elif m == "nearest_frame":
                if nearest is None:
                    continue
                c50 = nearest.predict(audio_i, obs.audio_rate, n_frames=n50)
            elif m == "mismatched_audio":
                if len(test) < 2:
                    continue
                base_m, opts = VARIANTS[mismatch_method]
                if base_m not in synth.synths:
                    continue
                other = test[(i + 1) % len(test)]
                audio = _fit_length(other.signal(), len(audio_i))
                c50 = synth.predict(audio, obs.audio_rate, method=base_m, n_frames=n50, **opts)
            else:
                raise ValueError(f"unknown method {m!r}; choose from {', '.join(list(VARIANTS) + list(BASELINES))}")
            c25 = downsample_tracks(c50, src_rate=PARAM_RATE, dst_rate=obs.fps, n_frames=len(truth_c))
            preds[m] = c25
            silent = silences.get(obs.name)
            silent = None if silent is None or len(silent) != len(valid) else silent[valid]
            result.add(m, obs.name, observation_metrics(geom, truth, geom.decode(c25[valid]), silent=silent))
        if len(result.tracks) < keep_tracks:
            result.tracks[obs.name] = {"truth": truth_c, **preds}
    result.timings["predict_s"] = result.timings.get("predict_s", 0.0) + time.perf_counter() - t1


def evaluate_fold(geom: NodeGeometry, train: Sequence[Observation], test: Sequence[Observation], *,
                  methods: Sequence[str], result: EvaluationResult, n_states: int, n_clusters: int,
                  appearance_energy: float, seed: int, keep_tracks: int = 0,
                  progress: Callable[[str], None] | None = None, fit_options: dict | None = None,
                  silences: dict[str, np.ndarray] | None = None, mismatch_method: str = "hmcm") -> None:
    """Train the synthesisers on ``train`` and score ``test``.

    ``fit_options``: further keyword arguments of :meth:`SpeechSynthesiser.fit` (e.g. ``speech_deltas=1``)."""
    base = {VARIANTS[m][0] for m in methods if m in VARIANTS}
    if "mismatched_audio" in methods:
        base.add(VARIANTS[mismatch_method][0])
    base = sorted(base or {VARIANTS[mismatch_method][0]})
    t0 = time.perf_counter()
    synth = SpeechSynthesiser.fit(train, node="eval", methods=base, n_states=n_states, n_clusters=n_clusters,
                                  appearance_energy=appearance_energy, seed=seed, progress=progress,
                                  **(fit_options or {}))
    result.timings["fit_s"] = result.timings.get("fit_s", 0.0) + time.perf_counter() - t0
    nearest = NearestFrame(synth, train) if "nearest_frame" in methods else None
    score_observations(geom, synth, test, methods=methods, result=result, nearest=nearest, keep_tracks=keep_tracks,
                       silences=silences, mismatch_method=mismatch_method)


def cross_validate(model, corpus, *, node: str, methods: Sequence[str], folds: str | int = 10,
                   n_states: int = 120, n_clusters: int = 120, appearance_energy: float = 0.65, seed: int = 0,
                   keep_tracks: int = 4, progress: Callable[[str], None] | None = None,
                   max_folds: int | None = None, focus: tuple[int, ...] | None = None,
                   fit_options: dict | None = None, mismatch_method: str = "hmcm") -> EvaluationResult:
    """The 11.1 protocol on ``model``'s own corpus (``fit_options``: see :func:`evaluate_fold`)."""
    from hierface.synthesis.stage import node_observations

    obs = node_observations(model, corpus, node)
    by_name = {o.name: o for o in obs}
    geom = NodeGeometry(model.node_model(node), tuple(model.spec.node(node).landmarks), focus)
    result = EvaluationResult(settings={"node": node, "folds": folds, "focus": list(focus) if focus else None, "n_states": n_states, "n_clusters": n_clusters,
                                        "appearance_energy": appearance_energy, "seed": seed,
                                        "methods": list(methods), "fit_options": dict(fit_options or {}),
                                        "mismatch_method": mismatch_method})
    silences = corpus_silences(corpus)
    fold_sets = make_folds(list(by_name), folds, seed=seed)
    if max_folds is not None:
        fold_sets = fold_sets[:max_folds]
    for k, test_names in enumerate(fold_sets):
        if progress:
            progress(f"fold {k + 1}/{len(fold_sets)}: {len(test_names)} held-out observation(s)")
        test = [by_name[n] for n in test_names]
        train = [o for n, o in by_name.items() if n not in set(test_names)]
        evaluate_fold(geom, train, test, methods=methods, result=result, n_states=n_states, n_clusters=n_clusters,
                      appearance_energy=appearance_energy, seed=seed, keep_tracks=keep_tracks, progress=progress,
                      fit_options=fit_options, silences=silences, mismatch_method=mismatch_method)
    result.settings["n_folds_run"] = len(fold_sets)
    return result


def encode_corpus_node(model, corpus, node: str, *, progress: bool = False) -> np.ndarray:
    """Encode every frame of another corpus through ``node``'s models: (F, k) ``c`` (NaN without a face)."""
    from hierface.progress import progress_bar

    nm = model.node_model(node)
    out = np.full((corpus.n_frames, nm.appearance.n_components), np.nan)
    lm = corpus.landmarks
    for i, frame in enumerate(progress_bar(corpus.iter_frames(), total=corpus.n_frames, desc=f"encoding {node}",
                                           enabled=progress)):
        if np.isfinite(lm[i]).all():
            out[i] = nm.encode(frame, lm[i])["c"]
    return out


def held_out(model, test_corpus, *, node: str, methods: Sequence[str], keep_tracks: int = 4,
             progress: Callable[[str], None] | None = None, show_bars: bool = False,
             mismatch_method: str = "hmcm") -> EvaluationResult:
    """Evaluate the synthesisers already in ``model`` on another recording of the speaker."""
    from hierface.synthesis.stage import load_speech_stage, model_corpus, node_observations

    synth = load_speech_stage(model)
    if synth.node != node:
        node = synth.node
    train_corpus = model_corpus(model)
    train = node_observations(model, train_corpus, node)
    C = encode_corpus_node(model, test_corpus, node, progress=show_bars)
    test = [Observation(o.name, C[o.frame_start:o.frame_stop], test_corpus.observation_audio(o.name),
                        test_corpus.audio_sample_rate, test_corpus.fps) for o in test_corpus.observations]
    geom = NodeGeometry(model.node_model(node), tuple(model.spec.node(node).landmarks))
    result = EvaluationResult(settings={"node": node, "protocol": "held-out", "test_corpus": str(test_corpus.root),
                                        "methods": list(methods), "mismatch_method": mismatch_method})
    nearest = NearestFrame(synth, train) if "nearest_frame" in methods else None
    score_observations(geom, synth, test, methods=methods, result=result, nearest=nearest, keep_tracks=keep_tracks,
                       silences=corpus_silences(test_corpus), mismatch_method=mismatch_method)
    return result


# ----------------------------------------------------------------------------
# synthetic speaker: synthesised mouth opening vs the generator's truth
# ----------------------------------------------------------------------------
def synthetic_true_opening(speaker_dir) -> dict[str, np.ndarray]:
    """The generator's true inner-lip height per clip of a synthetic speaker, ``{clip name: (N,)}``.

    ``speaker_dir`` is what :func:`hierface.synthspeaker.generate.generate_speaker` wrote
    (``manifest.json`` names each clip and its first frame on ``truth.npz``'s timeline).
    """
    import json
    from pathlib import Path

    d = Path(speaker_dir)
    manifest = json.loads((d / "manifest.json").read_text(encoding="utf-8"))
    with np.load(d / "truth.npz") as truth:
        lm = np.asarray(truth["landmarks"], np.float64)
    return {c["name"]: M.inner_lip_height(lm[c["start_frame"]:c["start_frame"] + c["n_frames"]])
            for c in manifest["clips"]}


def truth_opening_correlation(model, synth: SpeechSynthesiser, corpus, true_opening: dict[str, np.ndarray], *,
                              method: str = "hmcm", names: Sequence[str] | None = None,
                              **options) -> dict:
    """Correlation of the synthesised mouth opening with the true one, per observation of ``corpus``.

    Each observation's speech drives ``synth`` (``method`` and synthesis-time ``options`` as in
    :meth:`SpeechSynthesiser.predict`); the 50 Hz output is averaged to the video rate, decoded
    through ``model``'s node shape model and its inner-lip height (landmarks 61-63 vs 67-65)
    compared with ``true_opening[name]`` (e.g. :func:`synthetic_true_opening`).

    Returns ``{"per_observation": {name: r}, "mean": mean r, "pooled": r over all frames with
    each observation's means removed}``.
    """
    node = synth.node
    nm = model.node_model(node)
    geom = NodeGeometry(nm, tuple(model.spec.node(node).landmarks))
    wanted = None if names is None else set(names)
    per, ps, ts = {}, [], []
    for o in corpus.observations:
        if (wanted is not None and o.name not in wanted) or o.name not in true_opening:
            continue
        truth = np.asarray(true_opening[o.name], np.float64)[:o.n_frames]
        c50 = synth.predict(corpus.observation_audio(o.name), corpus.audio_sample_rate, method=method,
                            n_frames=int(round(o.n_frames * PARAM_RATE / corpus.fps)), **options)
        c25 = downsample_tracks(c50, src_rate=PARAM_RATE, dst_rate=corpus.fps, n_frames=o.n_frames)
        shapes = np.stack([nm.appearance.decode_shape(c).reshape(-1, 2) for c in c25])
        opening = geom.opening(shapes)[:len(truth)]
        per[o.name] = M.correlation(opening, truth)
        ps.append(opening - opening.mean())
        ts.append(truth - truth.mean())
    if not per:
        raise ValueError("no observation of the corpus has a true mouth opening")
    pooled = M.correlation(np.concatenate(ps), np.concatenate(ts))
    return {"per_observation": per, "mean": float(np.nanmean(list(per.values()))), "pooled": float(pooled)}
