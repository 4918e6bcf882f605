"""Speech -> mouth by regression on a window of speech context, and real mouths on its path.

Beyond the thesis. The SAM (Ch. 5-6) and the HMCM (Ch. 7-8) commit to a
discrete cluster or state per frame and return full-amplitude mouths; on modes
that the speech predicts only weakly such a guess costs up to sqrt(2) of the
constant (mean-mouth) error, where a least-squares estimate shrinks towards the
mean and costs at most as much. Speaker-specific audio-to-face work since
(Taylor et al. 2017, Karras et al. 2017, Suwajanakorn et al. 2017) regresses a
whole parameter vector on a *window* of acoustic context, with future context
because the visible mouth leads the sound by 100-300 ms at onsets.

:class:`TrajectoryRegressor` does that:

* **input** -- the speech parameter rows (the model's speech PCA, plus
  deltas when the model has them) at 50 Hz, standardised, stacked over the
  offsets ``-past .. +future`` (every ``stride``-th frame): row ``t`` of the
  design matrix is ``[s_{t-past}, ..., s_t, ..., s_{t+future}]``, the track's
  first / last row repeated beyond its ends;
* **output** -- the node's whole appearance vector ``c`` at 50 Hz;
* **model** -- ridge regression in closed form (``model="ridge"``), its
  penalty ``alpha`` and window chosen by cross-validation over whole
  observations (``cv_folds`` groups); or a one-hidden-layer perceptron on the
  same window (``model="mlp"``, scikit-learn's ``MLPRegressor``; its weights
  are stored as arrays and applied with numpy).

The output at frame ``t`` depends on speech frames ``t - past .. t + future``
only (:attr:`context_`), so a streaming caller that waits for ``future``
frames of lookahead gets exactly the offline result.

**Real mouths on the predicted path** (``output="select"``). Regression
under-articulates (a mean-ward mouth) and a mean of many mouths blurs teeth and
tongue. So the trajectory is used as a *target* for unit selection over the
training video's real frames (the thesis trellis of Ch. 8 with a regression
target in place of the HMM state): at the training video rate, the
``select_k`` training frames nearest the predicted ``c`` are the candidates of
each output frame; a Viterbi path minimises the target cost (squared distance
to the prediction) plus ``join_weight`` times the join cost (zero from a frame
to the one that followed it in its recording; otherwise the squared distance
between that natural successor and the candidate). Distances are Euclidean in
``c``, whose modes carry their own variance, so large modes count most. The
chosen frames are held for the 50 Hz rows whose centres they cover.

**Rest in silence** (the *rest gate*). The training data's silences teach the
regression the speaker's resting mouth, but only for silences that sound like
the training recordings' silences; in another recording's pauses (room noise,
another microphone) a perceptron extrapolates and the mouth can stay half
open. Two things are learned from the training labels (the word alignment's
``sil`` frames, else an energy measure, :mod:`hierface.speech.activity`):

* P(silence | speech context): a logistic regression on the same standardised
  window. Linear in the window, it extrapolates monotonically: frames much
  quieter than the training speech read as silence;
* the range of the speaker's real resting mouths: their mean ``rest``, the
  spread of the first ``rest_modes`` appearance modes over silent frames, and
  the radius (``rest_quantile`` of the silent frames' distances from ``rest``
  in those whitened modes) that holds most of them.

Where the context sounds silent, a predicted mouth outside that range is drawn
back onto its edge, in proportion to P(silence)::

    c_t = r_t + p_t (rest + f_t (r_t - rest) - r_t),   f_t = min(1, radius / d_t)

(``r_t`` the regression's output, ``d_t`` its whitened distance from ``rest``).
A prediction inside the range -- as for the training speaker's own silences --
is left alone, so accuracy on such speech is unchanged, while a speech-like
mouth in another recording's pause closes to a resting one. ``rest_gate=False``
turns it off; a regressor trained without labels (or read from an older model
file) has none.
"""

from __future__ import annotations

import logging
import os
import warnings
from collections.abc import Mapping, Sequence
from typing import Literal

import numpy as np

from hierface.errors import ModelFileError

from hierface.io.model_arrays import check_format, check_model_array, scalar
from hierface.models.tracks import TrackError, as_track_list, paired_tracks
from hierface.speech.context import append_deltas

log = logging.getLogger(__name__)

__all__ = ["TrajectoryRegressor", "window_offsets", "stack_window", "viterbi_select"]

DEFAULT_WINDOWS = ((6, 12), (8, 16), (10, 20), (12, 24))
DEFAULT_ALPHAS = tuple(float(a) for a in np.logspace(0, 5, 11))
#: Rows of the window design matrix built at a time (about 14 MB of float64 for the widest default window)
CHUNK_ROWS = 4096


def window_offsets(past: int, future: int, stride: int = 1) -> np.ndarray:
    """Frame offsets ``0, ±stride, ±2 stride ...`` within ``-past .. +future``, and both ends."""
    if past < 0 or future < 0:
        raise ValueError(f"past and future must be >= 0, got {past}, {future}")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    offs = set(range(0, -past - 1, -stride)) | set(range(0, future + 1, stride)) | {-past, future}
    return np.array(sorted(offs), dtype=np.int64)


def stack_window(S: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """``(T, k)`` -> ``(T, k * len(offsets))``: row ``t`` holds ``S[t + o]`` for each offset, edges repeated."""
    S = np.asarray(S)
    T = S.shape[0]
    idx = np.clip(np.arange(T)[:, None] + np.asarray(offsets)[None, :], 0, T - 1)
    return S[idx].reshape(T, -1)


def _ridge_solve(G: np.ndarray, XtY: np.ndarray, alpha: float) -> np.ndarray:
    D = G.shape[0]
    return np.linalg.solve(G + alpha * np.eye(D), XtY)


def viterbi_select(target: np.ndarray, database: np.ndarray, successor: np.ndarray, *, k: int = 8,
                   join_weight: float = 1.0) -> np.ndarray:
    """Indices into ``database`` of the real frames that best follow ``target`` (see the module notes).

    Parameters
    ----------
    target : (T, d)
        The predicted appearance track at the database's rate.
    database : (N, d)
        Real training frames.
    successor : (N,) int
        Index of the frame that followed each database frame in its recording, ``-1`` at an end.
    k : int
        Candidates per output frame (the nearest ``k`` to the target).
    join_weight : float
        Weight of the join cost against the target cost.
    """
    target = np.asarray(target, np.float64)
    db = np.asarray(database, np.float64)
    T = target.shape[0]
    k = int(min(max(k, 1), len(db)))
    db_sq = np.einsum("ij,ij->i", db, db)
    # squared distances of every target frame to every database frame, in blocks
    cand = np.empty((T, k), np.int64)
    tcost = np.empty((T, k))
    for a in range(0, T, 256):
        t = target[a:a + 256]
        d2 = db_sq[None, :] - 2.0 * t @ db.T + np.einsum("ij,ij->i", t, t)[:, None]
        part = np.argpartition(d2, k - 1, axis=1)[:, :k] if k < len(db) else np.tile(np.arange(len(db)), (len(t), 1))
        cand[a:a + 256] = part
        tcost[a:a + 256] = np.maximum(np.take_along_axis(d2, part, axis=1), 0.0)
    succ_vec = db[np.where(successor >= 0, successor, np.arange(len(db)))]  # natural next appearance
    score = tcost[0].copy()
    back = np.zeros((T, k), np.int64)
    for t in range(1, T):
        prev, cur = cand[t - 1], cand[t]
        nxt = succ_vec[prev]  # (k, d)
        join = ((nxt[:, None, :] - db[cur][None, :, :]) ** 2).sum(-1)  # (k_prev, k_cur)
        join[successor[prev][:, None] == cur[None, :]] = 0.0
        total = score[:, None] + join_weight * join
        back[t] = np.argmin(total, axis=0)
        score = total[back[t], np.arange(k)] + tcost[t]
    path = np.empty(T, np.int64)
    j = int(np.argmin(score))
    for t in range(T - 1, -1, -1):
        path[t] = cand[t, j]
        j = back[t, j]
    return path


#: epochs at most, and epochs without a better validation score before a perceptron's training stops
MLP_MAX_EPOCHS, MLP_PATIENCE = 200, 8
#: a validation score must beat the best by this much to count as better (scikit-learn's ``tol``)
_MLP_TOL = 1e-4


def validation_layout(lengths: Sequence[int], *, fraction: float, seed: int,
                      by: Literal["observations", "rows"] = "observations") -> tuple[np.ndarray, int]:
    """``(layout, n_train)``: the rows of the concatenated observations (``lengths`` rows each) ordered
    training rows first, then about ``fraction`` of them held out for validation (each part in its
    original order).

    ``by="observations"``: whole observations are held out, drawn in a seeded random order until they
    hold at least ``fraction`` of the rows (neighbouring frames of one recording are nearly the same,
    so held-out rows beside trained ones would not show over-fitting). With one observation, or when
    the observations drawn would take more than twice ``fraction``, the last ``fraction`` of the rows
    of the whole are held out instead (still unseen speech, as the speech is continuous).
    ``by="rows"``: ``ceil(fraction * n)`` rows drawn at random."""
    lengths = np.asarray(lengths, np.int64)
    n = int(lengths.sum())
    want = max(1, int(np.ceil(fraction * n)))
    if by == "rows":
        out = np.zeros(n, bool)
        out[np.random.default_rng(seed).permutation(n)[:want]] = True
        return np.concatenate([np.flatnonzero(~out), np.flatnonzero(out)]).astype(np.int64), n - want
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    held: list[int] = []
    if len(lengths) >= 2:
        got = 0
        for o in np.random.default_rng(seed).permutation(len(lengths)):
            if got >= want:
                break
            held.append(int(o))
            got += int(lengths[o])
        if got > 2 * want or got >= n:
            held = []
    if not held:
        return np.arange(n, dtype=np.int64), n - want
    held_set = set(held)
    keep = [o for o in range(len(lengths)) if o not in held_set]
    runs = [np.arange(starts[o], starts[o] + lengths[o]) for o in keep + held]
    return np.concatenate(runs).astype(np.int64), n - int(lengths[held].sum())


def _check_interrupted(caught, i: int) -> None:
    """scikit-learn catches Ctrl-C (and hierface's SIGTERM) inside its training loop and returns a
    half-trained network, with a warning: stop here instead of saving it as the model."""
    if any(str(w.message).startswith("Training interrupted by user") for w in caught):
        raise KeyboardInterrupt(f"interrupted while fitting perceptron {i}")


def _fit_held_out_stopping(X: np.ndarray, y: np.ndarray, n_train: int, mlp, i: int):
    """``mlp`` trained epoch by epoch on rows ``:n_train`` of ``X``/``y`` (views, no copy), stopped when
    the R^2 of rows ``n_train:`` has not improved by ``_MLP_TOL`` for ``MLP_PATIENCE`` epochs; the best
    epoch's weights are kept (scikit-learn's early-stopping rule, on rows of our choosing)."""
    import sklearn

    X_tr, y_tr, X_val, y_val = X[:n_train], y[:n_train], X[n_train:], y[n_train:]
    best, best_score, stale, epochs = None, -np.inf, 0, 0
    with sklearn.config_context(assume_finite=True):  # the window is finite; skip the per-epoch scan
        for epochs in range(1, MLP_MAX_EPOCHS + 1):
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", UserWarning)
                mlp.partial_fit(X_tr, y_tr)
            _check_interrupted(caught, i)
            score = float(mlp.score(X_val, y_val)) if len(y_val) >= 2 else -mlp.loss_
            stale = stale + 1 if not score >= best_score + _MLP_TOL else 0
            if score > best_score:
                best_score = score
                best = ([c.copy() for c in mlp.coefs_], [b.copy() for b in mlp.intercepts_])
            if stale > MLP_PATIENCE:
                break
        else:
            log.info("perceptron %d stopped at %d epochs before converging", i, MLP_MAX_EPOCHS)
    if best is not None:
        mlp.coefs_, mlp.intercepts_ = best
    log.debug("perceptron %d: %d epochs, best held-out R^2 %.4f", i, epochs, best_score)
    return mlp


class TrajectoryRegressor:
    """Speech context window -> appearance vector, by ridge regression or a small perceptron.

    Parameters
    ----------
    windows : sequence of (past, future)
        Candidate context windows in 50 Hz frames; cross-validation picks one (a single
        pair skips the search).
    alphas : sequence of float
        Candidate ridge penalties (on standardised inputs); cross-validation picks one.
    stride : int
        Keep every ``stride``-th frame of the window (1 = all).
    model : {"ridge", "mlp"}
        The regression model.
    hidden : int
        Hidden units of the perceptron (``model="mlp"``).
    mlp_alpha : float
        L2 penalty of the perceptron.
    n_ensemble : int
        Perceptrons averaged (different seeds); stored as one network with ``n_ensemble * hidden`` units.
    deltas, delta_window : int
        Orders of regression deltas over ``±delta_window`` frames appended to the speech rows
        before the window is stacked (0 = none; for a model whose speech already has them).
    cv_folds : int
        Folds (groups of whole observations) for choosing the window and ``alpha``.
    output : {"regress", "select"}
        What :meth:`predict` returns: the regression's trajectory, or real training
        frames chosen along it (needs the ``frames`` given to :meth:`fit`).
    select_k, join_weight : int, float
        Candidates per frame and join-cost weight of the selection.
    rest_gate : bool
        Draw the trajectory back into the range of the speaker's resting mouths where the speech
        context sounds silent (module notes; only when :meth:`fit` was given ``silent`` labels).
    rest_modes, rest_quantile : int, float
        Appearance modes that measure the distance from rest, and the fraction of the training
        silences' real mouths that the range holds.
    input_mfcc : int
        What the speech rows ``S`` are, for the caller that computes them
        (:class:`hierface.synthesis.pipeline.SpeechSynthesiser`): 0 = the speech model's parameters
        (its PCA, what SAM and HMCM see); ``N`` > 0 = the speech front end's ``N`` normalised
        cepstra before any PCA (:func:`hierface.synthesis.pipeline.regressor_features`).
    mlp_validation : {"observations", "rows"}
        The rows held out to stop each perceptron's training (``validation_fraction`` of them;
        training stops when their score has not improved for 8 epochs, and the best epoch's weights
        are kept): ``"observations"``, whole observations (chosen by ``random_state``; a single
        observation gives its last rows), so the stop reflects unseen speech; ``"rows"``, random
        rows, as scikit-learn's own early stopping draws them (their neighbours are trained on).
        Either way the held-out rows are laid out last in the one float32 window, so no copy of it
        is made (scikit-learn's early stopping copies it).
    validation_fraction : float
        Share of the training rows held out by ``mlp_validation``.
    random_state : int
        Seed of the fold split and the perceptron.

    Attributes
    ----------
    past_, future_, alpha_ : int, int, float
        The chosen window and penalty.
    context_ : tuple[int, int]
        ``(past_, future_)``: output frame ``t`` depends on speech frames ``t-past_ .. t+future_``.
    cv_table_ : (n_windows, n_alphas) array
        Cross-validated mean squared error of ``c`` for every candidate (ridge).
    rest_coef_, rest_bias_ : (n_window_inputs,), float
        The rest gate's logistic weights and bias (empty: no gate).
    rest_, rest_scale_, rest_radius_ : (d,), (rest_modes,), float
        Mean resting appearance, spread of its first modes, and the range's radius.
    """

    def __init__(self, *, windows: Sequence[tuple[int, int]] = DEFAULT_WINDOWS,
                 alphas: Sequence[float] = DEFAULT_ALPHAS, stride: int = 2,
                 model: Literal["ridge", "mlp"] = "ridge", hidden: int = 256, mlp_alpha: float = 1e-2,
                 n_ensemble: int = 1, deltas: int = 0, delta_window: int = 2, cv_folds: int = 5, output: Literal["regress", "select"] = "regress", select_k: int = 10,
                 join_weight: float = 1.0, rest_gate: bool = True, rest_modes: int = 3, rest_quantile: float = 0.9,
                 input_mfcc: int = 0, mlp_validation: Literal["observations", "rows"] = "observations",
                 validation_fraction: float = 0.1, random_state: int = 0) -> None:
        self.windows = tuple((int(p), int(f)) for p, f in windows)
        self.alphas = tuple(float(a) for a in alphas)
        self.stride = int(stride)
        self.model = model
        self.hidden = int(hidden)
        self.mlp_alpha = float(mlp_alpha)
        self.n_ensemble = int(n_ensemble)
        self.deltas = int(deltas)
        self.delta_window = int(delta_window)
        self.cv_folds = int(cv_folds)
        self.output = output
        self.select_k = int(select_k)
        self.join_weight = float(join_weight)
        self.rest_gate = bool(rest_gate)
        self.rest_modes = int(rest_modes)
        self.rest_quantile = float(rest_quantile)
        if int(input_mfcc) < 0:
            raise ValueError(f"input_mfcc must be >= 0, got {input_mfcc}")
        self.input_mfcc = int(input_mfcc)
        if mlp_validation not in ("observations", "rows"):
            raise ValueError(f"mlp_validation must be 'observations' or 'rows', got {mlp_validation!r}")
        if not 0 < float(validation_fraction) < 0.5:
            raise ValueError(f"validation_fraction must be in (0, 0.5), got {validation_fraction}")
        self.mlp_validation = mlp_validation
        self.validation_fraction = float(validation_fraction)
        self.random_state = int(random_state)

    # ------------------------------------------------------------------ fitting
    def _features(self, S: np.ndarray) -> np.ndarray:
        return append_deltas(S, order=self.deltas, window=self.delta_window) if self.deltas else S

    def _design_chunks(self, S_list: Sequence[np.ndarray], offsets: np.ndarray, observations: Sequence[int],
                       starts: np.ndarray, *, rows: int | None = None):
        """The standardised window rows of ``observations`` (indices into ``S_list``), a few observations at
        a time: yields ``(X, index)``, ``X`` ``(n, n_window_inputs)`` float64 rows of consecutive
        observations and ``index`` their rows' positions in the concatenated corpus (``starts``: each
        observation's first row). Memory: one block of about ``rows`` rows (default :data:`CHUNK_ROWS`),
        refilled for the next chunk (so a caller may change ``X`` but must not keep it), never the
        corpus's design matrix (3.3 KB per 50 Hz frame for the widest default window)."""
        observations = list(observations)
        if not observations:
            return
        rows = CHUNK_ROWS if rows is None else int(rows)
        cap = rows + max(len(S_list[i]) for i in observations)
        block = np.empty((cap, S_list[observations[0]].shape[1] * len(offsets)))
        index = np.empty(cap, np.int64)
        n = 0
        for i in observations:
            s = S_list[i]
            block[n:n + len(s)] = stack_window((s - self.s_mean_) / self.s_std_, offsets)
            index[n:n + len(s)] = np.arange(starts[i], starts[i] + len(s))
            n += len(s)
            if n >= rows:
                yield block[:n], index[:n]
                n = 0
        if n:
            yield block[:n], index[:n]

    def _design_mean(self, S_list: Sequence[np.ndarray], offsets: np.ndarray, starts: np.ndarray) -> np.ndarray:
        """Column means of the whole design matrix, summed row after row as numpy's ``X.mean(axis=0)`` sums
        them (so that the centred rows are the same numbers as centring the whole matrix)."""
        total = None
        for X, _ in self._design_chunks(S_list, offsets, range(len(S_list)), starts):
            total = np.add.reduce(X if total is None else np.vstack([total[None], X]), axis=0)
        return total / int(starts[-1] + len(S_list[-1]))

    def _fold_moments(self, S_list: Sequence[np.ndarray], offsets: np.ndarray, Y: np.ndarray, starts: np.ndarray,
                      fold_of_obs: np.ndarray, n_folds: int, x_center: np.ndarray) -> list[dict]:
        """Per fold, the moments of its rows centred by ``x_center``: the count ``n``, sums ``sx``
        and ``sy``, ``G = X^T X``, ``XtY = X^T Y`` and ``yy = sum ||y||^2`` (float64), built chunk by chunk.

        Every cross-validation quantity follows from them: a fold's training part is the sum of the other
        folds' moments (the whole's minus its own), its held-out error a quadratic form in its own."""
        D, d = len(x_center), Y.shape[1]
        out = []
        for k in range(n_folds):
            m = {"n": 0, "sx": np.zeros(D), "sy": np.zeros(d), "G": np.zeros((D, D)), "XtY": np.zeros((D, d)),
                 "yy": 0.0}
            for X, rows in self._design_chunks(S_list, offsets, np.flatnonzero(fold_of_obs == k), starts):
                X -= x_center
                Yk = Y[rows]
                m["n"] += len(X)
                m["sx"] += X.sum(axis=0)
                m["sy"] += Yk.sum(axis=0)
                m["G"] += X.T @ X
                m["XtY"] += X.T @ Yk
                m["yy"] += float(np.einsum("ij,ij->", Yk, Yk))
            out.append(m)
        return out

    def fit(self, A_list: np.ndarray | Sequence[np.ndarray], S_list: np.ndarray | Sequence[np.ndarray], *,
            frames: Sequence[np.ndarray] | None = None, fps: float | None = None,
            silent: Sequence[np.ndarray] | None = None) -> "TrajectoryRegressor":
        """Fit on 50 Hz appearance tracks ``A_list`` and speech tracks ``S_list`` (one pair per observation).

        ``frames`` (optional): the same observations' appearance at the video rate ``fps``
        (real frames, for ``output="select"``). ``silent`` (optional): per observation, a 50 Hz
        bool mask of its silent frames, for the rest gate (module notes)."""
        if self.model not in ("ridge", "mlp"):
            raise ValueError(f"model must be 'ridge' or 'mlp', got {self.model!r}")
        if not self.windows or not self.alphas:
            raise ValueError("windows and alphas must not be empty")
        A, S = paired_tracks(A_list, S_list)
        n_in = int(S[0].shape[1])
        S = [self._features(s) for s in S]
        S_all = np.concatenate(S)
        A_all = np.concatenate(A)
        self.s_mean_ = S_all.mean(axis=0)
        self.s_std_ = np.maximum(S_all.std(axis=0), 1e-8)
        del S_all
        self.a_mean_ = A_all.mean(axis=0)
        Y = A_all - self.a_mean_
        del A_all  # the rest gate takes its silent rows from A itself
        lengths = np.array([len(a) for a in A])
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        n_folds = int(min(self.cv_folds, len(A)))
        order = np.random.default_rng(self.random_state).permutation(len(A))
        fold_of_obs = np.empty(len(A), np.int64)
        fold_of_obs[order] = np.arange(len(A)) % max(n_folds, 1)
        table = np.full((len(self.windows), len(self.alphas)), np.nan)
        for wi, (p, f) in enumerate(self.windows):
            if len(self.windows) == 1 and len(self.alphas) == 1 or n_folds < 2:
                break
            offsets = window_offsets(p, f, self.stride)
            folds = self._fold_moments(S, offsets, Y, starts, fold_of_obs, n_folds,
                                       self._design_mean(S, offsets, starts))
            table[wi] = self._cv_errors(folds)
            del folds  # before the next window's (D x D per fold: constant in corpus length)
        if np.isfinite(table).any():
            table /= len(Y)
            wi, ai = np.unravel_index(np.nanargmin(table), table.shape)
        else:
            wi, ai = 0, 0
        self.cv_table_ = table
        self.past_, self.future_ = self.windows[wi]
        self.alpha_ = self.alphas[ai]
        offsets = window_offsets(self.past_, self.future_, self.stride)
        self.x_mean_ = self._design_mean(S, offsets, starts)
        if self.model == "ridge":
            D = len(self.x_mean_)
            G, XtY = np.zeros((D, D)), np.zeros((D, Y.shape[1]))
            for X, rows in self._design_chunks(S, offsets, range(len(S)), starts):
                X -= self.x_mean_
                G += X.T @ X
                XtY += X.T @ Y[rows]
            self.coef_ = _ridge_solve(G, XtY, self.alpha_)
            self.hidden_weights_ = np.zeros((0, 0))
            self.hidden_bias_ = np.zeros(0)
        # the perceptrons and the rest gate read the centred window in float32, the one whole-corpus copy of
        # it, filled chunk by chunk (the same numbers as centring the float64 matrix and converting it); with
        # held-out observations its rows are laid out training rows first, so both parts are views
        layout, n_train = None, len(Y)
        if self.model != "ridge":
            layout, n_train = validation_layout(lengths, fraction=self.validation_fraction, seed=self.random_state,
                                                by=self.mlp_validation)
        where = None if layout is None else np.argsort(layout)  # X32's row of each corpus row
        X32 = np.empty((len(Y), len(self.x_mean_)), np.float32)
        for X, rows in self._design_chunks(S, offsets, range(len(S)), starts):
            X -= self.x_mean_
            if where is None:
                X32[rows[0]:rows[-1] + 1] = X
            else:
                X32[where[rows[0]:rows[-1] + 1]] = X
        if self.model != "ridge":
            self._fit_mlp(X32, Y if layout is None else Y[layout], n_train=n_train)
        self._fit_rest_gate(X32, A, silent, layout=layout)
        del X32
        self.n_features_in_ = n_in
        self.n_outputs_ = int(A[0].shape[1])
        self._store_frames(frames, fps)
        log.info("trajectory regressor: window -%d..+%d (stride %d), alpha %.3g, %s, %d frames",
                 self.past_, self.future_, self.stride, self.alpha_, self.model, len(Y))
        return self

    def _cv_errors(self, folds: list[dict]) -> np.ndarray:
        """Summed held-out squared error of every ``alpha`` over the folds, from the folds' moments
        (:meth:`_fold_moments`).

        For fold ``k``, the training part's centred Gram and cross-products are the other folds' sums
        less their mean's outer products; the ridge solution for each ``alpha`` is taken in the Gram's
        eigenbasis, and the held-out rows' error ``sum ||(x - m_x) W + m_y - y||^2`` expands into the
        fold's own moments, so no held-out row is needed again."""
        n_all = sum(m["n"] for m in folds)
        G, XtY = sum(m["G"] for m in folds), sum(m["XtY"] for m in folds)
        sx, sy = sum(m["sx"] for m in folds), sum(m["sy"] for m in folds)
        errors = np.zeros(len(self.alphas))
        for m in folds:
            n_tr = n_all - m["n"]
            mx, my = (sx - m["sx"]) / n_tr, (sy - m["sy"]) / n_tr
            Gk = (G - m["G"]) - n_tr * np.outer(mx, mx)
            XtYk = (XtY - m["XtY"]) - n_tr * np.outer(mx, my)
            evals, evecs = np.linalg.eigh(Gk)
            proj = evecs.T @ XtYk
            # the held-out rows' moments about the training part's means, in the eigenbasis
            Suu = m["G"] - np.outer(m["sx"], mx) - np.outer(mx, m["sx"]) + m["n"] * np.outer(mx, mx)
            Suv = m["XtY"] - np.outer(m["sx"], my) - np.outer(mx, m["sy"]) + m["n"] * np.outer(mx, my)
            Svv = m["yy"] - 2.0 * float(my @ m["sy"]) + m["n"] * float(my @ my)
            Suu_e = evecs.T @ Suu @ evecs
            Suv_e = evecs.T @ Suv
            for ai, alpha in enumerate(self.alphas):
                Q = proj / (evals + alpha)[:, None]
                errors[ai] += float(np.einsum("ij,ij->", Q, Suu_e @ Q)) - 2.0 * float(np.einsum("ij,ij->", Q, Suv_e)) \
                    + Svv
        return errors

    def _fit_mlp(self, X32: np.ndarray, Y: np.ndarray, *, n_train: int) -> None:
        """``n_ensemble`` perceptrons (seeds ``random_state + i``) on the centred float32 window ``X32``
        (rows ``n_train ..`` held out to stop the training, :func:`validation_layout`), stored as one
        wide hidden layer.

        The mean of M one-hidden-layer networks of H units each is itself one network of M*H
        units whose output weights are divided by M, so prediction and storage stay the same."""
        y_scale = float(np.sqrt((Y ** 2).mean())) or 1.0
        target = (Y / y_scale).astype(np.float32)
        d = Y.shape[1]
        if d == 1:
            target = target[:, 0]
        weights, biases, coefs, intercepts = [], [], [], []
        for i in range(max(1, self.n_ensemble)):
            # a RandomState, not a seed: each epoch's partial_fit then draws a new shuffle of the rows
            mlp = _fit_held_out_stopping(X32, target, n_train, self._mlp(np.random.RandomState(self.random_state + i)),
                                         i)
            weights.append(np.asarray(mlp.coefs_[0], np.float64))
            biases.append(np.asarray(mlp.intercepts_[0], np.float64))
            coefs.append(np.asarray(mlp.coefs_[1], np.float64).reshape(-1, d))
            intercepts.append(np.asarray(mlp.intercepts_[1], np.float64).reshape(d))
        m = len(weights)
        self.hidden_weights_ = np.concatenate(weights, axis=1)
        self.hidden_bias_ = np.concatenate(biases)
        self.coef_ = np.concatenate(coefs) * (y_scale / m)
        self.a_mean_ = self.a_mean_ + np.mean(intercepts, axis=0) * y_scale

    def _mlp(self, random_state):
        from sklearn.neural_network import MLPRegressor

        return MLPRegressor(hidden_layer_sizes=(self.hidden,), alpha=self.mlp_alpha, learning_rate_init=1e-3,
                            batch_size=256, random_state=random_state)

    def _fit_rest_gate(self, X32: np.ndarray, A: Sequence[np.ndarray],
                       silent: Sequence[np.ndarray] | None, *, layout: np.ndarray | None = None) -> None:
        """The logistic P(silence | window) on the centred float32 window ``X32`` (its rows the corpus
        rows ``layout``, if given) and the mean resting appearance (module notes)."""
        self._no_rest_gate()
        if silent is None:
            return
        masks = [np.asarray(m, bool).ravel() for m in silent]
        if len(masks) != len(A) or any(len(m) != len(a) for m, a in zip(masks, A)):
            raise TrackError("silent must give one 50 Hz mask per observation, as long as its appearance track")
        y = np.concatenate(masks)
        if layout is not None:
            y = y[layout]
        n_sil = int(y.sum())
        if min(n_sil, len(y) - n_sil) < 50:
            log.info("rest gate: only %d silent and %d speech frames in the training data; no gate", n_sil,
                     len(y) - n_sil)
            return
        from sklearn.exceptions import ConvergenceWarning
        from sklearn.linear_model import LogisticRegression

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            gate = LogisticRegression(C=1.0, max_iter=500).fit(X32, y)
        self.rest_coef_ = np.asarray(gate.coef_[0], np.float64)
        self.rest_bias_ = float(gate.intercept_[0])
        resting = np.concatenate([a[m] for a, m in zip(A, masks)])  # the silent rows, in corpus order
        self.rest_ = resting.mean(axis=0)
        k = max(1, min(self.rest_modes, resting.shape[1]))
        self.rest_scale_ = np.maximum(resting[:, :k].std(axis=0), 1e-9)
        self.rest_radius_ = float(np.quantile(self._rest_distance(resting), self.rest_quantile))
        log.info("rest gate: %d silent of %d frames, training accuracy %.3f, radius %.2f", n_sil, len(y),
                 float(gate.score(X32, y)), self.rest_radius_)

    def _no_rest_gate(self) -> None:
        self.rest_coef_, self.rest_bias_ = np.zeros(0), 0.0
        self.rest_, self.rest_scale_, self.rest_radius_ = np.zeros(0), np.zeros(0), 0.0

    def _rest_distance(self, C: np.ndarray) -> np.ndarray:
        k = len(self.rest_scale_)
        return np.linalg.norm((C[:, :k] - self.rest_[:k]) / self.rest_scale_, axis=1)

    def _store_frames(self, frames: Sequence[np.ndarray] | None, fps: float | None) -> None:
        if frames is None:
            self.frames_ = np.zeros((0, len(self.a_mean_)))
            self.successor_ = np.zeros(0, np.int64)
            self.frames_fps_ = 0.0
            return
        if fps is None or not fps > 0:
            raise ValueError("fps (the video rate of frames) is required with frames")
        F = as_track_list(frames, name="frames")
        self.frames_ = np.concatenate(F)
        succ = np.arange(1, len(self.frames_) + 1)
        ends = np.cumsum([len(f) for f in F]) - 1
        succ[ends] = -1
        self.successor_ = succ.astype(np.int64)
        self.frames_fps_ = float(fps)

    # ------------------------------------------------------------------ synthesis
    @property
    def context_(self) -> tuple[int, int]:
        """Speech frames ``(before, after)`` frame ``t`` that its output depends on (window plus deltas)."""
        self._check_fitted()
        extra = self.deltas * self.delta_window
        return int(self.past_) + extra, int(self.future_) + extra

    def _check_fitted(self) -> None:
        if not hasattr(self, "coef_"):
            raise TrackError("this regressor is not fitted yet; call fit(A_list, S_list) first")

    def regress(self, S: np.ndarray) -> np.ndarray:
        """The regression's trajectory ``(T, d)`` for one ``(T, k)`` speech track."""
        self._check_fitted()
        (S,) = as_track_list(np.asarray(S), name="S")
        if S.shape[1] != self.n_features_in_:
            raise TrackError(f"speech track has {S.shape[1]} columns; this regressor was trained on "
                             f"{self.n_features_in_}")
        X = stack_window((self._features(S) - self.s_mean_) / self.s_std_,
                         window_offsets(self.past_, self.future_, self.stride))
        return self.predict_design(X - self.x_mean_)

    def predict_design(self, X: np.ndarray) -> np.ndarray:
        """The output ``(N, d)`` for centred window rows ``X`` ``(N, n_window_inputs)``: standardised speech
        stacked over the window, minus ``x_mean_`` (what :meth:`regress` builds; a streaming caller that
        stacks windows itself passes them here so that it gets the same perceptrons and rest gate)."""
        H = np.maximum(X @ self.hidden_weights_ + self.hidden_bias_, 0.0) if self.hidden_weights_.size else X
        C = H @ self.coef_ + self.a_mean_
        if self.rest_gate and self.has_rest_gate:
            p = self.silence_probability(X)
            f = np.minimum(1.0, self.rest_radius_ / np.maximum(self._rest_distance(C), 1e-12))
            C += (p * (f - 1.0))[:, None] * (C - self.rest_)  # = p (rest + f (C - rest) - C)
        return C

    @property
    def has_rest_gate(self) -> bool:
        """Whether a rest gate was learned (see the module notes)."""
        return bool(getattr(self, "rest_coef_", np.zeros(0)).size)

    def silence_probability(self, X: np.ndarray) -> np.ndarray:
        """The rest gate's P(silence) for centred window rows ``X`` (:meth:`regress` builds them)."""
        z = np.clip(X @ self.rest_coef_ + self.rest_bias_, -60.0, 60.0)
        return 1.0 / (1.0 + np.exp(-z))

    def predict(self, S: np.ndarray, *, output: str | None = None) -> np.ndarray:
        """Appearance track ``(T, d)`` at 50 Hz for a ``(T, k)`` speech track."""
        out = self.output if output is None else output
        C = self.regress(S)
        if out == "regress":
            return C
        if out != "select":
            raise ValueError(f"output must be 'regress' or 'select', got {out!r}")
        if not len(self.frames_):
            raise TrackError("this regressor keeps no training frames to select from; fit it with frames=")
        return self.select(C)

    def select(self, C: np.ndarray, *, rate: float = 50.0) -> np.ndarray:
        """Real training frames along the trajectory ``C`` (at ``rate`` Hz), held at ``rate`` Hz."""
        from hierface.models.interpolate import resample_track

        T = len(C)
        fps = self.frames_fps_
        n_v = max(1, int(round(T * fps / rate)))
        target = resample_track(C, src_rate=rate, dst_rate=fps, n_frames=n_v)
        path = viterbi_select(target, self.frames_, self.successor_, k=self.select_k, join_weight=self.join_weight)
        held = np.minimum(((np.arange(T) + 0.5) * fps / rate).astype(np.int64), n_v - 1)
        return self.frames_[path[held]]

    # ------------------------------------------------------------------ files
    def hyperparameters(self) -> dict[str, np.ndarray]:
        """The settings that define a fit (fitted or not), as the ``hp_*`` arrays :meth:`to_arrays` saves:
        a saved regressor whose ``hp_*`` differ from a new one's was fitted with other settings
        (:func:`saved_hyperparameters`)."""
        return {
            "hp_windows": np.asarray(self.windows, np.int64).reshape(-1, 2),
            "hp_alphas": np.asarray(self.alphas, np.float64),
            "hp_stride": np.asarray(self.stride),
            "hp_model": np.asarray(self.model),
            "hp_hidden": np.asarray(self.hidden),
            "hp_mlp_alpha": np.asarray(self.mlp_alpha),
            "hp_n_ensemble": np.asarray(self.n_ensemble),
            "hp_deltas": np.asarray(self.deltas),
            "hp_delta_window": np.asarray(self.delta_window),
            "hp_cv_folds": np.asarray(self.cv_folds),
            "hp_output": np.asarray(self.output),
            "hp_select_k": np.asarray(self.select_k),
            "hp_join_weight": np.asarray(self.join_weight),
            "hp_rest_gate": np.asarray(self.rest_gate),
            "hp_rest_modes": np.asarray(self.rest_modes),
            "hp_rest_quantile": np.asarray(self.rest_quantile),
            "hp_input_mfcc": np.asarray(self.input_mfcc),
            "hp_mlp_validation": np.asarray(self.mlp_validation),
            "hp_validation_fraction": np.asarray(self.validation_fraction),
            "hp_random_state": np.asarray(self.random_state),
        }

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Hyper-parameters and learned arrays, for :func:`hierface.io.files.write_npz`."""
        self._check_fitted()
        return {
            "format": np.asarray("hierface.TrajectoryRegressor"),
            "version": np.asarray(1),
            **self.hyperparameters(),
            "past": np.asarray(self.past_), "future": np.asarray(self.future_), "alpha": np.asarray(self.alpha_),
            "cv_table": self.cv_table_, "s_mean": self.s_mean_, "s_std": self.s_std_, "x_mean": self.x_mean_,
            "a_mean": self.a_mean_, "coef": self.coef_, "hidden_weights": self.hidden_weights_,
            "hidden_bias": self.hidden_bias_, "frames": self.frames_, "successor": self.successor_,
            "frames_fps": np.asarray(self.frames_fps_),
            "rest_coef": self.rest_coef_, "rest_bias": np.asarray(self.rest_bias_), "rest": self.rest_,
            "rest_scale": self.rest_scale_, "rest_radius": np.asarray(self.rest_radius_),
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], *, source: str = "") -> "TrajectoryRegressor":
        """Rebuild a fitted regressor from :meth:`to_arrays` output; raises ModelFileError on any mismatch."""
        check_format(arrays, "TrajectoryRegressor", source=source)

        def s(name):
            return scalar(arrays, name, source=source)

        obj = cls(windows=[tuple(w) for w in check_model_array(arrays, "hp_windows", (None, 2), source=source)],
                  alphas=check_model_array(arrays, "hp_alphas", (None,), source=source), stride=int(s("hp_stride")),
                  model=str(s("hp_model")), hidden=int(s("hp_hidden")), mlp_alpha=float(s("hp_mlp_alpha")),
                  n_ensemble=int(s("hp_n_ensemble")), deltas=int(s("hp_deltas")),
                  delta_window=int(s("hp_delta_window")),
                  cv_folds=int(s("hp_cv_folds")), output=str(s("hp_output")), select_k=int(s("hp_select_k")),
                  join_weight=float(s("hp_join_weight")), random_state=int(s("hp_random_state")),
                  **({"mlp_validation": str(s("hp_mlp_validation")),
                      "validation_fraction": float(s("hp_validation_fraction"))}
                     if "hp_mlp_validation" in arrays else {"mlp_validation": "rows"}))
        obj.past_, obj.future_, obj.alpha_ = int(s("past")), int(s("future")), float(s("alpha"))
        if obj.past_ < 0 or obj.future_ < 0 or obj.stride < 1:
            raise ModelFileError(f"{source}: window -{obj.past_}..+{obj.future_} (stride {obj.stride}) is invalid")
        obj.cv_table_ = np.asarray(arrays["cv_table"]) if "cv_table" in arrays else np.zeros((0, 0))
        k = check_model_array(arrays, "s_mean", (None,), source=source).shape[0]
        if obj.deltas < 0 or obj.delta_window < 1 or k % (obj.deltas + 1):
            raise ModelFileError(f"{source}: {k} speech features do not fit deltas={obj.deltas}")
        obj.s_mean_ = np.asarray(arrays["s_mean"], np.float64)
        obj.s_std_ = check_model_array(arrays, "s_std", (k,), source=source).astype(np.float64)
        n_in = k * len(window_offsets(obj.past_, obj.future_, obj.stride))
        obj.x_mean_ = check_model_array(arrays, "x_mean", (n_in,), source=source).astype(np.float64)
        obj.a_mean_ = check_model_array(arrays, "a_mean", (None,), source=source).astype(np.float64)
        d = obj.a_mean_.shape[0]
        hw = check_model_array(arrays, "hidden_weights", (None, None), source=source).astype(np.float64)
        if hw.size:
            if hw.shape[0] != n_in:
                raise ModelFileError(f"{source}: hidden_weights has {hw.shape[0]} rows, the window gives {n_in}")
            obj.hidden_weights_ = hw
            obj.hidden_bias_ = check_model_array(arrays, "hidden_bias", (hw.shape[1],), source=source).astype(np.float64)
            n_mid = hw.shape[1]
        else:
            obj.hidden_weights_, obj.hidden_bias_ = np.zeros((0, 0)), np.zeros(0)
            n_mid = n_in
        obj.coef_ = check_model_array(arrays, "coef", (n_mid, d), source=source).astype(np.float64)
        obj.frames_ = check_model_array(arrays, "frames", (None, d), source=source).astype(np.float64)
        obj.successor_ = check_model_array(arrays, "successor", (obj.frames_.shape[0],), source=source).astype(np.int64)
        if len(obj.successor_) and (obj.successor_.min() < -1 or obj.successor_.max() >= len(obj.frames_)):
            raise ModelFileError(f"{source}: successor indices out of range")
        obj.frames_fps_ = float(s("frames_fps"))
        if "hp_rest_gate" in arrays:
            obj.rest_gate = bool(s("hp_rest_gate"))
            obj.rest_modes, obj.rest_quantile = int(s("hp_rest_modes")), float(s("hp_rest_quantile"))
        obj.input_mfcc = int(s("hp_input_mfcc")) if "hp_input_mfcc" in arrays else 0  # older files: speech parameters
        if obj.input_mfcc < 0:
            raise ModelFileError(f"{source}: input_mfcc {obj.input_mfcc} is invalid")
        obj._no_rest_gate()
        if "rest_coef" in arrays and np.asarray(arrays["rest_coef"]).size:  # older files have no gate
            obj.rest_coef_ = check_model_array(arrays, "rest_coef", (n_in,), source=source).astype(np.float64)
            obj.rest_bias_ = float(s("rest_bias"))
            obj.rest_ = check_model_array(arrays, "rest", (d,), source=source).astype(np.float64)
            obj.rest_scale_ = check_model_array(arrays, "rest_scale", (None,), source=source).astype(np.float64)
            obj.rest_radius_ = float(s("rest_radius"))
            if not 1 <= len(obj.rest_scale_) <= d or obj.rest_scale_.min() <= 0 or not obj.rest_radius_ >= 0:
                raise ModelFileError(f"{source}: the rest gate's scale or radius is invalid")
        obj.n_features_in_, obj.n_outputs_ = int(k // (obj.deltas + 1)), int(d)
        return obj


def saved_hyperparameters(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The ``hp_*`` arrays of a saved regressor (``regress.npz``), without loading its weights. A setting
    the file predates gets the behaviour of its time: the constructor's default, except the rest gate
    (a file from before it has none, as :meth:`TrajectoryRegressor.from_arrays` reads it) and the
    perceptrons' stopping rows (scikit-learn's random rows, before held-out observations)."""
    saved = {**TrajectoryRegressor().hyperparameters(), "hp_rest_gate": np.asarray(False),
             "hp_mlp_validation": np.asarray("rows")}
    with np.load(path, allow_pickle=False) as z:
        saved.update({k: np.asarray(z[k]) for k in z.files if k.startswith("hp_")})
    return saved


def changed_hyperparameters(saved: Mapping[str, np.ndarray], wanted: Mapping[str, np.ndarray]) -> list[str]:
    """``name saved -> wanted`` for each setting that differs (an empty list: the same fit would result)."""
    def show(v):
        return "-" if v is None else np.asarray(v).tolist()

    out = []
    for key, want in wanted.items():
        have = saved.get(key)
        same = have is not None and np.shape(have) == np.shape(want) and (
            np.array_equal(have, want) if np.asarray(want).dtype.kind in "USbiu" else np.allclose(have, want))
        if not same:
            out.append(f"{key[3:]} {show(have)} -> {show(want)}")
    return out
