"""Trellis errors (8.1)/(8.2), the greedy pick (8.3), the DP option and Viterbi decoding."""

from __future__ import annotations

import itertools

import numpy as np
from numpy.testing import assert_allclose, assert_array_equal

from hierface.synthesis.hmcm import thesis_column_errors, trellis_search, viterbi


def test_errors_8_1_hand():
    cand_speech = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]])
    E = thesis_column_errors(None, np.zeros((3, 1)), cand_speech, np.array([0.0, 0.0]), np.eye(1), np.diag([1.0, 4.0]))
    assert_allclose(E, [0.0, 1.0, 1.0])


def test_errors_8_2_hand():
    prev_app = np.array([[0.0], [2.0]])
    cur_app = np.array([[1.0], [3.0]])
    cur_speech = np.array([[1.0, 0.0], [0.0, 3.0]])
    b_t = np.array([0.0, 1.0])
    # links, Sigma_A = 4: c=1 -> (1 + 1)/4 = 0.5 ; c=3 -> (9 + 1)/4 = 2.5
    # speech, Sigma_M = diag(1, 4): [1,0] -> 1 + 1/4 = 1.25 ; [0,3] -> 4/4 = 1
    E = thesis_column_errors(prev_app, cur_app, cur_speech, b_t, np.array([[4.0]]), np.diag([1.0, 4.0]))
    assert_allclose(E, [0.5 * 1.25, 2.5 * 1.0])


def _tiny():
    train_app = np.array([[0.0], [1.0], [5.0], [6.0]])
    train_speech = np.array([[0.0], [2.0], [0.0], [2.0]])
    members = [np.array([0, 1]), np.array([2, 3])]
    seq_end = np.full(4, 3)
    covs = np.array([np.eye(1), np.eye(1)])
    return train_app, train_speech, members, seq_end, covs


def test_thesis_trellis_tiny_hand():
    app, sp, members, seq_end, covs = _tiny()
    Q = np.array([0, 1])
    S_in = np.array([[2.0], [1.8]])
    # column 1: speech errors (0-2)^2 = 4, (2-2)^2 = 0 -> frame 1
    # column 2: links summed over both previous candidates: to 5: 25+16 = 41, to 6: 36+25 = 61
    #           speech: (0-1.8)^2 = 3.24, (2-1.8)^2 = 0.04 -> E = 132.84, 2.44 -> frame 3
    out = trellis_search(Q, S_in, members, app, sp, seq_end, covs, covs, method="thesis")
    assert_array_equal(out, [1, 3])


def test_viterbi_trellis_tiny_hand():
    app, sp, members, seq_end, covs = _tiny()
    Q = np.array([0, 1])
    S_in = np.array([[2.0], [1.8]])
    # D1 = [4, 0]; to 5: min(4+25, 0+16) + 3.24 = 19.24 ; to 6: min(4+36, 0+25) + 0.04 = 25.04
    out = trellis_search(Q, S_in, members, app, sp, seq_end, covs, covs, method="viterbi", smooth_weight=1.0)
    assert_array_equal(out, [1, 2])
    # with no smoothness term the DP picks the best speech match per column
    out0 = trellis_search(Q, S_in, members, app, sp, seq_end, covs, covs, method="viterbi", smooth_weight=0.0)
    assert_array_equal(out0, [1, 3])


def test_viterbi_trellis_matches_brute_force():
    rng = np.random.default_rng(4)
    N, T = 12, 4
    app = rng.normal(size=(N, 2))
    sp = rng.normal(size=(N, 2))
    members = [np.array([0, 1, 2]), np.array([3, 4, 5, 6]), np.array([7, 8, 9, 10, 11])]
    seq_end = np.full(N, N - 1)
    A = rng.normal(size=(3, 2, 2))
    app_covs = A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(2)
    sp_covs = np.array([np.diag(rng.uniform(0.5, 2, 2)) for _ in range(3)])
    Q = np.array([0, 2, 2, 1])
    S_in = rng.normal(size=(T, 2))
    w = 0.7

    def m(x, cov):
        return float(x @ np.linalg.solve(cov, x))

    best = np.inf
    for path in itertools.product(*[members[q] for q in Q]):
        cost = sum(m(sp[path[t]] - S_in[t], sp_covs[Q[t]]) for t in range(T))
        cost += w * sum(m(app[path[t - 1]] - app[path[t]], app_covs[Q[t]]) for t in range(1, T))
        if cost < best:
            best, best_path = cost, path
    out = trellis_search(Q, S_in, members, app, sp, seq_end, app_covs, sp_covs, method="viterbi", smooth_weight=w)
    assert_array_equal(out, best_path)


def test_pathlets_are_consecutive_runs_clipped_at_observation_end():
    rng = np.random.default_rng(2)
    N = 30
    app = rng.normal(size=(N, 1))
    sp = rng.normal(size=(N, 1))
    seq_end = np.repeat([14, 29], 15)
    members = [np.arange(0, 30, 2), np.arange(1, 30, 2)]
    covs = np.array([np.eye(1), np.eye(1)])
    Q = rng.integers(0, 2, size=11)
    S_in = rng.normal(size=(11, 1))
    for method in ("thesis", "viterbi"):
        out = trellis_search(Q, S_in, members, app, sp, seq_end, covs, covs, method=method, pathlet=3)
        for t0 in range(0, 11, 3):
            seg = out[t0 : t0 + 3]
            s = seg[0]
            assert s in members[Q[t0]]
            expect = np.minimum(s + np.arange(seg.size), seq_end[s])
            assert_array_equal(seg, expect)


def test_viterbi_decoder_matches_brute_force():
    rng = np.random.default_rng(7)
    k, T = 3, 5
    ls = np.log(rng.dirichlet(np.ones(k)))
    lt = np.log(rng.dirichlet(np.ones(k), size=k))
    le = rng.normal(size=(T, k))
    best = max(
        itertools.product(range(k), repeat=T),
        key=lambda p: ls[p[0]] + le[0, p[0]] + sum(lt[p[t - 1], p[t]] + le[t, p[t]] for t in range(1, T)),
    )
    assert_array_equal(viterbi(ls, lt, le), best)


def test_viterbi_respects_forbidden_transitions():
    ls = np.log(np.array([1.0, 0.0]) + 1e-300)
    with np.errstate(divide="ignore"):
        lt = np.log(np.array([[0.0, 1.0], [0.0, 1.0]]))
    le = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 0.0]])  # emissions prefer state 0 later, but 1 -> 0 is impossible
    assert_array_equal(viterbi(ls, lt, le), [0, 1, 1])


def test_link_sums_equal_the_distance_table():
    from scipy.spatial.distance import cdist

    from hierface.synthesis.hmcm import _link_sums

    rng = np.random.default_rng(5)
    prev = rng.standard_normal((40, 6)) * 3.0 + 50.0  # far from the origin: no cancellation either
    cur = rng.standard_normal((25, 6)) + 50.0
    assert_allclose(_link_sums(prev, cur), cdist(prev, cur, "sqeuclidean").sum(axis=0), rtol=1e-12)


def test_thesis_trellis_equals_column_errors_on_random_data():
    """trellis_search(method="thesis") = argmin of thesis_column_errors (8.1)/(8.2), column by column."""
    rng = np.random.default_rng(6)
    n_train, d_a, d_s, n_states, T = 60, 3, 2, 4, 25
    app = rng.standard_normal((n_train, d_a))
    sp = rng.standard_normal((n_train, d_s))
    members = [np.flatnonzero(np.arange(n_train) % n_states == q) for q in range(n_states)]
    seq_end = np.full(n_train, n_train - 1)
    A = rng.standard_normal((n_states, d_a, d_a))
    app_covs = A @ A.transpose(0, 2, 1) + 0.5 * np.eye(d_a)
    S = rng.standard_normal((n_states, d_s, d_s))
    sp_covs = S @ S.transpose(0, 2, 1) + 0.5 * np.eye(d_s)
    Q = rng.integers(0, n_states, T)
    S_in = rng.standard_normal((T, d_s))
    out = trellis_search(Q, S_in, members, app, sp, seq_end, app_covs, sp_covs, method="thesis")
    prev = None
    for t in range(T):
        cand = members[Q[t]]
        E = thesis_column_errors(prev, app[cand], sp[cand], S_in[t], app_covs[Q[t]], sp_covs[Q[t]])
        assert out[t] == cand[np.argmin(E)]
        prev = app[cand]
