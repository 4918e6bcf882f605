"""The two-way repeated-measures ANOVA against hand-computed values and scipy."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import stats

from hierface.mcgurk.stats import mean_se, rm_anova_2way

# 3 subjects x A(2) x B(2); the sums of squares below were worked out by hand:
# grand mean 2.25; SS_A 18.75, SS_AxS 1.5; SS_B 0.75, SS_BxS 1.5; SS_AB 0.75, SS_ABxS 1.5; SS_total 28.25
Y = np.array([[[2, 4], [1, 1]],
              [[3, 5], [2, 2]],
              [[4, 3], [0, 0]]], dtype=float)


def test_hand_computed_2x2():
    r = rm_anova_2way(Y, names=("type", "size"))
    a, b, ab = r["type"], r["size"], r["type x size"]
    assert_allclose([a.ss, a.ss_error, a.df, a.df_error, a.F], [18.75, 1.5, 1, 2, 25.0])
    assert_allclose([b.ss, b.ss_error, b.F], [0.75, 1.5, 1.0])
    assert_allclose([ab.ss, ab.ss_error, ab.df, ab.df_error, ab.F], [0.75, 1.5, 1, 2, 1.0])
    # F(1, 2) = t(2)^2: p = 1 - t / sqrt(2 + t^2)
    assert_allclose(a.p, 1 - 5 / np.sqrt(27), rtol=1e-10)
    assert_allclose(b.p, 1 - 1 / np.sqrt(3), rtol=1e-10)
    assert_allclose(a.partial_eta_sq, 18.75 / 20.25)
    assert a.gg_epsilon == 1.0
    total = ((Y - Y.mean()) ** 2).sum()
    ss_s = 4 * ((Y.mean(axis=(1, 2)) - Y.mean()) ** 2).sum()
    assert_allclose(total, 28.25)
    assert_allclose(a.ss + a.ss_error + b.ss + b.ss_error + ab.ss + ab.ss_error + ss_s, total)


def test_two_level_effects_equal_paired_t_squared():
    rng = np.random.default_rng(3)
    y = rng.normal(size=(9, 2, 2)) + np.array([[0.0, 0.4], [1.0, 0.2]])
    r = rm_anova_2way(y)
    t_a = stats.ttest_rel(y[:, 0].mean(axis=1), y[:, 1].mean(axis=1))
    t_b = stats.ttest_rel(y[:, :, 0].mean(axis=1), y[:, :, 1].mean(axis=1))
    d = (y[:, 0, 0] - y[:, 0, 1]) - (y[:, 1, 0] - y[:, 1, 1])
    t_ab = stats.ttest_1samp(d, 0.0)
    assert_allclose([r["A"].F, r["B"].F, r["A x B"].F], [t_a.statistic ** 2, t_b.statistic ** 2, t_ab.statistic ** 2])
    assert_allclose([r["A"].p, r["B"].p, r["A x B"].p], [t_a.pvalue, t_b.pvalue, t_ab.pvalue])


def _oneway_rm(x):
    """One-way repeated-measures F of x[subject, level], written out independently."""
    n, k = x.shape
    gm = x.mean()
    ss_cond = n * ((x.mean(axis=0) - gm) ** 2).sum()
    ss_subj = k * ((x.mean(axis=1) - gm) ** 2).sum()
    ss_err = ((x - gm) ** 2).sum() - ss_cond - ss_subj
    return (ss_cond / (k - 1)) / (ss_err / ((k - 1) * (n - 1)))


def _gg(x):
    """Greenhouse-Geisser epsilon from the double-centred covariance matrix (Box's formula)."""
    k = x.shape[1]
    s = np.cov(x, rowvar=False)
    dc = s - s.mean(axis=0) - s.mean(axis=1)[:, None] + s.mean()
    return np.trace(dc) ** 2 / ((k - 1) * (dc ** 2).sum())


def test_2x3_against_one_way_decompositions():
    rng = np.random.default_rng(7)
    y = rng.normal(size=(8, 2, 3)) * np.array([1.0, 2.0, 0.5]) + np.array([[0, 1, 2], [0, 0.5, 0.2]])
    r = rm_anova_2way(y, names=("type", "size"))
    # with two types, the interaction is the one-way RM ANOVA of the type differences over size
    assert_allclose(r["type x size"].F, _oneway_rm(y[:, 0] - y[:, 1]))
    assert_allclose(r["size"].F, _oneway_rm(y.mean(axis=1)))
    assert_allclose(r["size"].gg_epsilon, _gg(y.mean(axis=1)))
    assert_allclose(r["type x size"].gg_epsilon, _gg(y[:, 0] - y[:, 1]))
    assert 0.5 <= r["size"].gg_epsilon <= 1.0
    e = r["size"]
    assert_allclose(e.p_gg, stats.f.sf(e.F, e.df * e.gg_epsilon, e.df_error * e.gg_epsilon))


def test_zero_error_variance_and_bad_shapes():
    y = np.zeros((4, 2, 3))
    y[:, 0] += 2  # every subject exactly the same: an effect with no error
    r = rm_anova_2way(y)
    assert r["A"].F == np.inf and r["A"].p == 0.0
    assert np.isnan(r["B"].F)
    with pytest.raises(ValueError):
        rm_anova_2way(np.zeros((1, 2, 2)))
    with pytest.raises(ValueError):
        rm_anova_2way(np.zeros((3, 2)))


def test_mean_se():
    m, se = mean_se(np.array([[1.0, 2.0], [3.0, 2.0], [5.0, 2.0]]))
    assert_allclose(m, [3.0, 2.0])
    assert_allclose(se, [2.0 / np.sqrt(3), 0.0])
