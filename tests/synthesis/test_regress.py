"""The context-window trajectory regressor and real-frame selection on its path."""

from __future__ import annotations

import numpy as np
import pytest

from hierface.errors import ModelFileError
from hierface.models.tracks import TrackError
from hierface.synthesis.regress import (TrajectoryRegressor, changed_hyperparameters, saved_hyperparameters,
                                       stack_window, validation_layout, viterbi_select, window_offsets)


def _fir_data(n_obs=12, T=200, k=3, seed=0, noise=0.0):
    """Appearance = a known linear filter of the speech with past *and* future taps."""
    rng = np.random.default_rng(seed)
    S, A = [], []
    for _ in range(n_obs):
        s = rng.normal(size=(T, k))
        s = np.cumsum(s, axis=0) * 0.1 + s  # some temporal structure
        pad = np.pad(s, ((4, 6), (0, 0)), mode="edge")
        # a_t = 0.8 s_{t+5}[0] - 0.5 s_{t-3}[1] ; 2nd output: s_t[2]
        a = np.stack([0.8 * pad[4 + 5:4 + 5 + T, 0] - 0.5 * pad[4 - 3:4 - 3 + T, 1], pad[4:4 + T, 2]], axis=1)
        A.append(a + noise * rng.normal(size=a.shape))
        S.append(s)
    return A, S


def test_window_offsets_and_stacking():
    np.testing.assert_array_equal(window_offsets(2, 3), [-2, -1, 0, 1, 2, 3])
    np.testing.assert_array_equal(window_offsets(5, 4, 2), [-5, -4, -2, 0, 2, 4])
    with pytest.raises(ValueError):
        window_offsets(-1, 2)
    S = np.arange(10, dtype=float).reshape(5, 2)
    X = stack_window(S, np.array([-1, 0, 2]))
    assert X.shape == (5, 6)
    np.testing.assert_array_equal(X[0], [0, 1, 0, 1, 4, 5])  # edge repeated before the start
    np.testing.assert_array_equal(X[4], [6, 7, 8, 9, 8, 9])  # and after the end


def test_ridge_recovers_a_filter_with_future_context():
    A, S = _fir_data()
    r = TrajectoryRegressor(windows=[(1, 1), (4, 6)], alphas=[1e-3, 10.0, 1e3], stride=1, cv_folds=4).fit(A, S)
    # cross-validation picks the window that holds both taps and a small penalty
    assert (r.past_, r.future_) == (4, 6)
    assert r.alpha_ < 100
    assert r.context_ == (4, 6)
    A_test, S_test = _fir_data(n_obs=1, seed=9)
    pred = r.predict(S_test[0])
    err = np.sqrt(((pred - A_test[0]) ** 2).mean())
    assert err < 0.02 * A_test[0].std(), err
    # the narrow window cannot see s_{t+5}: much worse
    narrow = TrajectoryRegressor(windows=[(1, 1)], alphas=[1e-3], stride=1).fit(A, S)
    assert np.sqrt(((narrow.predict(S_test[0]) - A_test[0]) ** 2).mean()) > 10 * err


def test_output_depends_only_on_the_window():
    A, S = _fir_data(noise=0.05)
    for deltas in (0, 1):
        r = TrajectoryRegressor(windows=[(4, 6)], alphas=[1.0], stride=2, deltas=deltas).fit(A, S)
        past, future = r.context_
        assert (past, future) == (4 + 2 * deltas, 6 + 2 * deltas)
        s = S[0].copy()
        full = r.predict(s)
        t = 100
        s2 = s.copy()
        s2[t + future + 1:] += 5.0  # change only frames beyond t + future
        s2[: t - past] -= 5.0  # and before t - past
        np.testing.assert_allclose(r.predict(s2)[t], full[t], atol=1e-10)
        # a prefix ending at t + future gives the same frame t (what a streaming caller relies on)
        np.testing.assert_allclose(r.predict(s[: t + future + 1])[t], full[t], atol=1e-10)
        changed = s.copy()
        changed[t + future] += 5.0  # ... and the last frame of the window does matter
        assert not np.allclose(r.predict(changed)[t], full[t])


def test_round_trip_and_tampered_arrays():
    A, S = _fir_data(n_obs=6, noise=0.05)
    frames = [a[::2] for a in A]
    r = TrajectoryRegressor(windows=[(2, 4), (4, 6)], alphas=[0.1, 10.0], deltas=1, input_mfcc=5).fit(
        A, S, frames=frames, fps=25.0)
    arrays = r.to_arrays()
    back = TrajectoryRegressor.from_arrays(arrays, source="test")
    assert back.input_mfcc == 5  # what its speech rows are, for the caller that computes them
    assert TrajectoryRegressor.from_arrays({k: v for k, v in arrays.items() if k != "hp_input_mfcc"}).input_mfcc == 0
    with pytest.raises(ModelFileError, match="input_mfcc"):
        TrajectoryRegressor.from_arrays({**arrays, "hp_input_mfcc": np.asarray(-1)}, source="test")
    with pytest.raises(ValueError, match="input_mfcc"):
        TrajectoryRegressor(input_mfcc=-2)
    np.testing.assert_allclose(back.predict(S[1]), r.predict(S[1]))
    np.testing.assert_allclose(back.predict(S[1], output="select"), r.predict(S[1], output="select"))
    bad = dict(arrays)
    bad["coef"] = bad["coef"][:-1]
    with pytest.raises(ModelFileError, match="coef"):
        TrajectoryRegressor.from_arrays(bad, source="test")
    bad = dict(arrays)
    bad["successor"] = np.full_like(arrays["successor"], len(arrays["frames"]) + 3)
    with pytest.raises(ModelFileError, match="successor"):
        TrajectoryRegressor.from_arrays(bad, source="test")
    bad = dict(arrays)
    bad["coef"] = np.where(np.arange(bad["coef"].size).reshape(bad["coef"].shape) == 0, np.nan, bad["coef"])
    with pytest.raises(ModelFileError, match="non-finite"):
        TrajectoryRegressor.from_arrays(bad, source="test")


def test_errors():
    A, S = _fir_data(n_obs=4)
    with pytest.raises(TrackError, match="not fitted"):
        TrajectoryRegressor().predict(S[0])
    r = TrajectoryRegressor(windows=[(2, 2)], alphas=[1.0]).fit(A, S)
    with pytest.raises(TrackError, match="columns"):
        r.predict(S[0][:, :2])
    with pytest.raises(TrackError, match="no training frames"):
        r.predict(S[0], output="select")
    with pytest.raises(TrackError, match="speech observations"):
        TrajectoryRegressor().fit(A, S[:3])


def test_viterbi_prefers_real_runs_and_follows_the_target():
    rng = np.random.default_rng(1)
    db = np.cumsum(rng.normal(size=(300, 4)), axis=0)  # one long smooth recording
    succ = np.append(np.arange(1, 300), -1)
    # the target is a stretch of the recording plus noise: the path recovers that stretch
    target = db[120:160] + 0.3 * rng.normal(size=(40, 4))
    path = viterbi_select(target, db, succ, k=6, join_weight=1.0)
    np.testing.assert_array_equal(path, np.arange(120, 160))
    # without the join cost the path takes the nearest frame each time
    greedy = viterbi_select(target, db, succ, k=6, join_weight=0.0)
    nearest = np.argmin(((target[:, None] - db[None]) ** 2).sum(-1), axis=1)
    np.testing.assert_array_equal(greedy, nearest)


def test_select_returns_real_frames_held_at_50hz():
    A, S = _fir_data(n_obs=6, noise=0.05)
    frames = [a[::2] for a in A]  # "video rate" = 25 fps real frames
    r = TrajectoryRegressor(windows=[(4, 6)], alphas=[1.0], output="select").fit(A, S, frames=frames, fps=25.0)
    out = r.predict(S[0])
    assert out.shape == A[0].shape
    db = np.concatenate(frames)
    # every row is one of the training frames, and rows 2i and 2i+1 hold the same frame
    d = ((out[:, None, :] - db[None]) ** 2).sum(-1).min(axis=1)
    assert d.max() < 1e-20
    np.testing.assert_array_equal(out[0::2], out[1::2])


def test_mlp_beats_ridge_on_a_nonlinear_map():
    rng = np.random.default_rng(2)
    S = [rng.normal(size=(300, 2)) for _ in range(8)]
    A = [np.abs(s[:, :1]) + 0.5 * s[:, 1:] ** 2 for s in S]  # even functions: no linear part
    kw = dict(windows=[(0, 0)], alphas=[1.0], stride=1)
    ridge = TrajectoryRegressor(**kw).fit(A[:6], S[:6])
    mlp = TrajectoryRegressor(model="mlp", hidden=32, **kw).fit(A[:6], S[:6])
    err = {name: np.sqrt(np.mean([((m.predict(s) - a) ** 2).mean() for a, s in zip(A[6:], S[6:])]))
           for name, m in (("ridge", ridge), ("mlp", mlp))}
    assert err["mlp"] < 0.5 * err["ridge"], err
    back = TrajectoryRegressor.from_arrays(mlp.to_arrays())
    np.testing.assert_allclose(back.predict(S[7]), mlp.predict(S[7]), atol=1e-9)


def test_mlp_ensemble_is_the_mean_of_its_members():
    rng = np.random.default_rng(3)
    S = [rng.normal(size=(120, 2)) for _ in range(4)]
    A = [np.tanh(s) for s in S]
    kw = dict(windows=[(1, 1)], alphas=[1.0], stride=1, model="mlp", hidden=8)
    pair = TrajectoryRegressor(n_ensemble=2, **kw).fit(A, S)
    one = TrajectoryRegressor(random_state=0, **kw).fit(A, S)
    two = TrajectoryRegressor(random_state=1, **kw).fit(A, S)
    assert pair.hidden_weights_.shape[1] == 16
    np.testing.assert_allclose(pair.predict(S[0]), (one.predict(S[0]) + two.predict(S[0])) / 2, atol=1e-9)


def _speech_and_pauses(n_obs=10, T=240, seed=3):
    """Speech tracks whose first feature is a level: high in speech, low in the pauses.

    The appearance is a linear map of the speech in speech frames; in pauses the spectrum is quiet
    and the mouth sits at a rest value plus noise. Returns A, S, the pause masks and the rest."""
    rng = np.random.default_rng(seed)
    A, S, M = [], [], []
    rest = np.array([0.0, 0.0])
    for _ in range(n_obs):
        pause = np.zeros(T, bool)
        for a in rng.choice(T - 40, size=3, replace=False):
            pause[a:a + 30] = True
        level = np.where(pause, -3.0, 1.0) + 0.2 * rng.normal(size=T)
        s = np.stack([level, rng.normal(size=T), rng.normal(size=T)], axis=1)
        s[pause, 1:] *= 0.01  # a quiet spectrum in the pauses
        a = np.stack([s[:, 1] + 0.5 * s[:, 2], s[:, 2]], axis=1)
        a[pause] = rest + 0.05 * rng.normal(size=(pause.sum(), 2))
        A.append(a)
        S.append(s)
        M.append(pause)
    return A, S, M, rest


def test_rest_gate_learns_the_rest_and_extrapolates_to_quieter_pauses():
    A, S, M, rest = _speech_and_pauses()
    reg = TrajectoryRegressor(windows=[(2, 2)], alphas=[1.0], stride=1, rest_modes=2).fit(A, S, silent=M)
    assert reg.has_rest_gate
    np.testing.assert_allclose(reg.rest_, rest, atol=0.05)
    np.testing.assert_allclose(reg.rest_scale_, 0.05, rtol=0.3)  # the spread of the real resting mouths
    # an unseen recording whose pause is far quieter and noisier than any training pause
    rng = np.random.default_rng(9)
    s = np.stack([np.r_[np.ones(60), np.full(60, -8.0), np.ones(60)], 3 * rng.normal(size=180),
                  3 * rng.normal(size=180)], axis=1)
    gated = reg.predict(s)
    plain = TrajectoryRegressor.from_arrays({**reg.to_arrays(), "hp_rest_gate": np.asarray(False)}).predict(s)
    inside = slice(65, 115)
    # in the pause every mouth is within the range of the training rests
    assert (reg._rest_distance(gated[inside]) <= reg.rest_radius_ * 1.01).all()
    assert (reg._rest_distance(plain[inside]) > 3 * reg.rest_radius_).mean() > 0.5
    np.testing.assert_allclose(gated[10:50], plain[10:50], atol=0.05)  # speech untouched


def test_rest_gate_leaves_the_training_speakers_own_silences_alone():
    A, S, M, rest = _speech_and_pauses(seed=4)
    reg = TrajectoryRegressor(windows=[(2, 2)], alphas=[1.0], stride=1, rest_modes=2).fit(A, S, silent=M)
    plain = TrajectoryRegressor.from_arrays({**reg.to_arrays(), "hp_rest_gate": np.asarray(False)})
    A2, S2, M2, _ = _speech_and_pauses(n_obs=3, seed=5)  # new recordings of the same kind
    for s, m in zip(S2, M2):
        changed = np.abs(reg.predict(s) - plain.predict(s)).max(axis=1) > 1e-6
        assert changed[m].mean() < 0.1  # its pauses' predictions already lie within the rest range


def test_rest_gate_round_trip_and_older_files():
    A, S, M, _ = _speech_and_pauses(n_obs=6)
    reg = TrajectoryRegressor(windows=[(1, 1)], alphas=[1.0], stride=1).fit(A, S, silent=M)
    arrays = reg.to_arrays()
    back = TrajectoryRegressor.from_arrays(arrays)
    np.testing.assert_array_equal(back.predict(S[0]), reg.predict(S[0]))
    old = {k: v for k, v in arrays.items() if not k.startswith(("rest", "hp_rest"))}
    assert not TrajectoryRegressor.from_arrays(old).has_rest_gate  # a file from before the gate
    with pytest.raises(ModelFileError):
        TrajectoryRegressor.from_arrays({**arrays, "rest_coef": arrays["rest_coef"][:-1]})
    with pytest.raises(TrackError):
        TrajectoryRegressor(windows=[(1, 1)], alphas=[1.0]).fit(A, S, silent=M[:-1])
    # too few silent frames: no gate, no error
    none = TrajectoryRegressor(windows=[(1, 1)], alphas=[1.0]).fit(A, S, silent=[np.zeros(len(a), bool) for a in A])
    assert not none.has_rest_gate


def test_saved_settings_are_compared_with_a_new_regressors(tmp_path):
    """What ``hierface train`` checks before it calls a saved regressor up to date."""
    from hierface.io.files import write_npz

    A, S, M, _ = _speech_and_pauses(n_obs=4)
    reg = TrajectoryRegressor(windows=[(1, 1)], alphas=[1.0], stride=1, mlp_alpha=0.5).fit(A, S, silent=M)
    write_npz(tmp_path / "regress.npz", reg.to_arrays())
    saved = saved_hyperparameters(tmp_path / "regress.npz")
    same = TrajectoryRegressor(windows=[(1, 1)], alphas=[1.0], stride=1, mlp_alpha=0.5)
    assert changed_hyperparameters(saved, same.hyperparameters()) == []  # unfitted: the settings alone
    other = TrajectoryRegressor(windows=[(1, 1), (2, 4)], alphas=[1.0], stride=1, mlp_alpha=30.0)
    changes = changed_hyperparameters(saved, other.hyperparameters())
    assert changes == ["windows [[1, 1]] -> [[1, 1], [2, 4]]", "mlp_alpha 0.5 -> 30.0"]
    # a file from before the rest gate (and before input_mfcc) was stored
    old = {k: v for k, v in reg.to_arrays().items() if k not in ("hp_rest_gate", "hp_rest_modes",
                                                                 "hp_rest_quantile", "hp_input_mfcc")}
    write_npz(tmp_path / "old.npz", old)
    assert changed_hyperparameters(saved_hyperparameters(tmp_path / "old.npz"), same.hyperparameters()) == \
        ["rest_gate False -> True"]


def test_validation_layout_holds_out_whole_observations_last():
    lengths = [100, 80, 120, 90, 110, 100, 95, 105, 100, 100]
    layout, n_train = validation_layout(lengths, fraction=0.1, seed=3)
    n = sum(lengths)
    assert sorted(layout.tolist()) == list(range(n))  # a permutation of the rows
    starts = np.r_[0, np.cumsum(lengths)[:-1]]
    obs_of = np.repeat(np.arange(len(lengths)), lengths)
    held = set(obs_of[layout[n_train:]].tolist())
    assert not held & set(obs_of[layout[:n_train]].tolist())  # no observation on both sides
    assert 0.1 * n <= n - n_train <= 0.2 * n
    for o in held:  # each held-out observation's rows in order
        rows = layout[n_train:][obs_of[layout[n_train:]] == o]
        np.testing.assert_array_equal(rows, np.arange(starts[o], starts[o] + lengths[o]))
    again, _ = validation_layout(lengths, fraction=0.1, seed=3)
    np.testing.assert_array_equal(again, layout)  # seeded
    assert not np.array_equal(validation_layout(lengths, fraction=0.1, seed=4)[0], layout)
    layout, n_train = validation_layout(lengths, fraction=0.1, seed=3, by="rows")
    assert sorted(layout.tolist()) == list(range(n)) and n - n_train == int(np.ceil(0.1 * n))
    assert (np.diff(layout[:n_train]) > 0).all() and (np.diff(layout[n_train:]) > 0).all()
    assert len(set(obs_of[layout[n_train:]].tolist())) == len(lengths)  # rows from every observation
    # one observation (or one far longer than the share): its last rows
    for one in ([500], [900, 50, 50]):
        layout, n_train = validation_layout(one, fraction=0.1, seed=0)
        np.testing.assert_array_equal(layout, np.arange(sum(one)))
        assert n_train == sum(one) - int(np.ceil(0.1 * sum(one)))


def test_held_out_stopping_keeps_the_best_epoch_and_stops_early(monkeypatch):
    """An over-fitting network (many units, few frames, no penalty): training stops within the patience
    of the best held-out score, and the weights kept are that epoch's."""
    import hierface.synthesis.regress as regress

    scores, kept = [], {}
    real = regress._fit_held_out_stopping

    def spy(X, y, n_train, mlp, i):
        real_score = type(mlp).score

        def score(self, Xv, yv):
            scores.append(real_score(self, Xv, yv))
            return scores[-1]

        monkeypatch.setattr(type(mlp), "score", score)
        out = real(X, y, n_train, mlp, i)
        monkeypatch.setattr(type(mlp), "score", real_score)
        kept["score"] = real_score(out, X[n_train:], y[n_train:])
        kept["n_val"] = len(y) - n_train
        return out

    monkeypatch.setattr(regress, "_fit_held_out_stopping", spy)
    rng = np.random.default_rng(5)
    S = [rng.normal(size=(60, 3)) for _ in range(10)]
    A = [np.tanh(s[:, :1]) + 0.7 * rng.normal(size=(60, 1)) for s in S]  # mostly noise: over-fits
    reg = TrajectoryRegressor(windows=[(2, 2)], alphas=[1.0], stride=1, model="mlp", hidden=256, mlp_alpha=0.0)
    reg.fit(A, S)
    assert kept["n_val"] == 60  # one whole observation of ten
    assert len(scores) < regress.MLP_MAX_EPOCHS
    best = int(np.argmax(scores))
    assert len(scores) - best - 1 > regress.MLP_PATIENCE  # not before the patience ran out
    assert kept["score"] == pytest.approx(max(scores), abs=1e-6)


def test_mlp_validation_setting_is_saved_and_older_files_read_as_random_rows(tmp_path):
    from hierface.io.files import write_npz

    A, S = _fir_data(n_obs=6, T=80)
    kw = dict(windows=[(1, 1)], alphas=[1.0], stride=1, model="mlp", hidden=8)
    reg = TrajectoryRegressor(**kw).fit(A, S)
    assert reg.mlp_validation == "observations"
    arrays = reg.to_arrays()
    assert TrajectoryRegressor.from_arrays(arrays).mlp_validation == "observations"
    rows = TrajectoryRegressor(mlp_validation="rows", **kw).fit(A, S)  # random rows held out
    assert not np.allclose(rows.predict(S[0]), reg.predict(S[0]))
    old = {k: v for k, v in arrays.items() if k not in ("hp_mlp_validation", "hp_validation_fraction")}
    assert TrajectoryRegressor.from_arrays(old).mlp_validation == "rows"
    write_npz(tmp_path / "old.npz", old)
    assert changed_hyperparameters(saved_hyperparameters(tmp_path / "old.npz"),
                                   TrajectoryRegressor(**kw).hyperparameters()) == \
        ["mlp_validation rows -> observations"]  # train refits a perceptron stopped the old way
    with pytest.raises(ValueError, match="mlp_validation"):
        TrajectoryRegressor(mlp_validation="random")
    with pytest.raises(ValueError, match="validation_fraction"):
        TrajectoryRegressor(validation_fraction=0.7)


@pytest.mark.parametrize("validation", ["observations", "rows"])
def test_perceptron_fit_copies_no_window(monkeypatch, validation):
    """scikit-learn's own early stopping splits (copies) the whole float32 window; the held-out rows are
    laid out last in it instead, and the perceptrons train on views. Traced peak of a two-epoch perceptron
    fit against a ridge fit of the same data (which builds the same window, for the rest gate)."""
    import tracemalloc

    import sklearn.linear_model  # noqa: F401  (imported before tracing)
    import sklearn.neural_network  # noqa: F401

    import hierface.synthesis.regress as regress

    monkeypatch.setattr(regress, "MLP_MAX_EPOCHS", 2)
    rng = np.random.default_rng(0)
    A = [rng.standard_normal((400, 4)) for _ in range(30)]
    S = [rng.standard_normal((400, 11)) for _ in range(30)]
    kw = dict(windows=[(10, 10)], alphas=[1.0], stride=1, hidden=4, random_state=0, mlp_validation=validation)
    window = sum(len(a) for a in A) * 11 * 21 * 4  # the float32 window's bytes

    def peak(model):
        TrajectoryRegressor(model=model, **kw).fit(A[:2], S[:2])  # warm the imports
        tracemalloc.start()
        try:
            TrajectoryRegressor(model=model, **kw).fit(A, S)
            return tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()

    ridge, mlp = peak("ridge"), peak("mlp")
    assert ridge > window  # the window is there in both
    assert mlp - ridge < 0.3 * window, (ridge / window, mlp / window)


def test_an_interrupt_inside_a_perceptron_fit_stops_the_fit(monkeypatch):
    """scikit-learn catches KeyboardInterrupt in its training loop and returns a half-trained network with
    a warning; the regressor raises it again rather than fit on (and be saved) half-trained."""
    from sklearn.neural_network import MLPRegressor

    calls = []

    def interrupted(self, *args, **kwargs):
        calls.append(1)
        raise KeyboardInterrupt

    monkeypatch.setattr(MLPRegressor, "_backprop", interrupted)
    A, S = _fir_data(n_obs=4, T=80)
    with pytest.raises(KeyboardInterrupt):
        TrajectoryRegressor(windows=[(1, 1)], alphas=[1.0], stride=1, model="mlp", hidden=8,
                            n_ensemble=2).fit(A, S)
    assert len(calls) == 1  # the second perceptron never started


def test_fit_holds_about_one_design_matrix_at_a_time():
    """Memory of a fit grows with the corpus through the window design matrix: the fit holds one of them
    (centred in place, filled without a concatenated copy, one fold's held-out rows at a time), not the
    four or more a naive fit holds (4.3x measured before; bound 2.5x the largest window's float64 matrix)."""
    import tracemalloc

    import sklearn.linear_model  # noqa: F401  (imported before tracing, as when other tests ran first)

    from hierface.synthesis.regress import DEFAULT_WINDOWS, window_offsets

    rng = np.random.default_rng(0)
    n_obs, T = 30, 250
    A = [rng.standard_normal((T, 20)) for _ in range(n_obs)]
    S = [rng.standard_normal((T, 11)) for _ in range(n_obs)]
    sil = [np.r_[np.ones(40, bool), np.zeros(T - 80, bool), np.ones(40, bool)] for _ in A]
    design = n_obs * T * 22 * max(len(window_offsets(p, f, 2)) for p, f in DEFAULT_WINDOWS) * 8
    tracemalloc.start()
    try:
        TrajectoryRegressor(model="ridge", deltas=1, random_state=0).fit(A, S, silent=sil)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2.5 * design, peak / design


def _one_shot_ridge_cv(A, S, r):
    """The reference fit, written out: the whole window design matrix of every candidate window, each fold's
    ridge fitted on the other folds' rows (centred on their own means) and scored on the fold's rows."""
    S_all = np.concatenate(S)
    Y = np.concatenate(A) - np.concatenate(A).mean(axis=0)
    mu, sd = S_all.mean(axis=0), np.maximum(S_all.std(axis=0), 1e-8)
    order = np.random.default_rng(r.random_state).permutation(len(A))
    fold_of_obs = np.empty(len(A), np.int64)
    fold_of_obs[order] = np.arange(len(A)) % r.cv_folds
    fold = np.repeat(fold_of_obs, [len(a) for a in A])
    table = np.zeros((len(r.windows), len(r.alphas)))
    for wi, (p, f) in enumerate(r.windows):
        X = np.concatenate([stack_window((s - mu) / sd, window_offsets(p, f, r.stride)) for s in S])
        for k in range(r.cv_folds):
            tr, te = fold != k, fold == k
            mx, my = X[tr].mean(axis=0), Y[tr].mean(axis=0)
            Xt = X[tr] - mx
            for ai, alpha in enumerate(r.alphas):
                W = np.linalg.solve(Xt.T @ Xt + alpha * np.eye(X.shape[1]), Xt.T @ (Y[tr] - my))
                table[wi, ai] += (((X[te] - mx) @ W + my - Y[te]) ** 2).sum()
    table /= len(Y)
    wi, ai = np.unravel_index(np.argmin(table), table.shape)
    p, f = r.windows[wi]
    X = np.concatenate([stack_window((s - mu) / sd, window_offsets(p, f, r.stride)) for s in S])
    Xc = X - X.mean(axis=0)
    coef = np.linalg.solve(Xc.T @ Xc + r.alphas[ai] * np.eye(X.shape[1]), Xc.T @ Y)
    return table, (p, f, r.alphas[ai]), X.mean(axis=0), coef


@pytest.mark.parametrize("chunk_rows", [1, 37, 100_000])
def test_chunked_fit_equals_the_one_shot_fit(monkeypatch, chunk_rows):
    """The fit builds the window rows a few observations at a time and cross-validates from per-fold
    moments (sums, Grams, cross-products); on hand-made tracks of uneven lengths it gives the one-shot
    fit's cross-validation table, window, penalty, input mean and coefficients, whatever the chunk size."""
    import hierface.synthesis.regress as regress

    rng = np.random.default_rng(4)
    A, S = [], []
    for T in (9, 14, 11, 20, 8, 17, 12, 15):
        s = np.cumsum(rng.normal(size=(T, 2)), axis=0) * 0.3 + rng.normal(size=(T, 2))
        A.append(np.stack([s[:, 0] - 0.4 * np.roll(s[:, 1], -2), 0.5 * s[:, 1]], axis=1) + 0.2 * rng.normal(size=(T, 2)))
        S.append(s)
    monkeypatch.setattr(regress, "CHUNK_ROWS", chunk_rows)
    r = TrajectoryRegressor(windows=((1, 2), (2, 3)), alphas=(0.1, 3.0, 100.0), stride=1, cv_folds=3,
                            rest_gate=False).fit(A, S)
    table, choice, x_mean, coef = _one_shot_ridge_cv(A, S, r)
    np.testing.assert_allclose(r.cv_table_, table, rtol=1e-9)
    assert (r.past_, r.future_, r.alpha_) == choice
    np.testing.assert_allclose(r.x_mean_, x_mean, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(r.coef_, coef, rtol=1e-9, atol=1e-12)


def test_chunk_size_changes_nothing_but_rounding(monkeypatch):
    """The perceptron and the rest gate read the same float32 window rows whatever the chunk size: the
    fitted arrays agree to the last bits (the input mean is summed in the same order)."""
    import hierface.synthesis.regress as regress

    A, S = _fir_data(n_obs=8, T=60, seed=2, noise=0.1)
    sil = [np.r_[np.ones(10, bool), np.zeros(40, bool), np.ones(10, bool)] for _ in A]
    fits = []
    for rows in (50, 100_000):
        monkeypatch.setattr(regress, "CHUNK_ROWS", rows)
        fits.append(TrajectoryRegressor(model="mlp", hidden=8, windows=((2, 4), (3, 6)), deltas=1,
                                        random_state=0).fit(A, S, silent=sil).to_arrays())
    for key, value in fits[0].items():
        if np.asarray(value).dtype.kind == "f" and key != "cv_table":
            np.testing.assert_array_equal(fits[1][key], value, err_msg=key)
    np.testing.assert_allclose(fits[1]["cv_table"], fits[0]["cv_table"], rtol=1e-12)


def test_fit_memory_grows_by_the_float32_window_only():
    """Peak traced memory against corpus length: the fit builds the float64 window rows a chunk at a time
    and keeps one whole-corpus array, the chosen window's centred rows in float32 (plus the per-frame
    tracks themselves). Measured growth per 50 Hz frame: 0.16 of the widest float64 design row; the fit
    that built whole design matrices grew by 1.62 rows per frame. Bound: 0.5."""
    import tracemalloc

    import sklearn.linear_model  # noqa: F401  (imported before tracing: a module is not a per-frame array)

    from hierface.synthesis.regress import DEFAULT_WINDOWS

    def peak(n_obs, T=250):
        rng = np.random.default_rng(0)
        A = [rng.standard_normal((T, 20)) for _ in range(n_obs)]
        S = [rng.standard_normal((T, 11)) for _ in range(n_obs)]
        sil = [np.r_[np.ones(40, bool), np.zeros(T - 80, bool), np.ones(40, bool)] for _ in A]
        tracemalloc.start()
        try:
            TrajectoryRegressor(model="ridge", deltas=1, random_state=0).fit(A, S, silent=sil)
            return tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()

    row = 22 * max(len(window_offsets(p, f, 2)) for p, f in DEFAULT_WINDOWS) * 8
    growth = (peak(60) - peak(20)) / (40 * 250)
    assert growth < 0.5 * row, growth / row
