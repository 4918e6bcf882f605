"""Statistics of the McGurk experiment: a two-way repeated-measures ANOVA and standard errors.

The design of thesis Sec. 12.4 is fully within-subject: every participant sees every video type
(real, synthetic) at every size (small, medium, large). The dependent variable is a participant's
number of McGurk responses in each type x size cell.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import stats


@dataclass(frozen=True)
class Effect:
    """One row of an ANOVA table."""

    name: str
    ss: float
    df: float
    ms: float
    ss_error: float
    df_error: float
    ms_error: float
    F: float
    p: float
    partial_eta_sq: float
    gg_epsilon: float  # Greenhouse-Geisser epsilon (1 for an effect with 1 df)
    p_gg: float  # p after the Greenhouse-Geisser correction

    def to_dict(self) -> dict:
        return asdict(self)

    def apa(self) -> str:
        """``F(1, 19) = 315.81, p < .001`` style text."""
        if np.isnan(self.F):
            return f"F({self.df:g}, {self.df_error:g}) undefined (no effect and no error variance)"
        if np.isinf(self.F):
            return f"F({self.df:g}, {self.df_error:g}) = inf (no within-subject error variance), p = 0"
        p = "p < .001" if self.p < 0.001 else f"p = {self.p:.3f}".replace("0.", ".", 1)
        return f"F({self.df:g}, {self.df_error:g}) = {self.F:.2f}, {p}"


def _gg_epsilon(scores: np.ndarray) -> float:
    """Greenhouse-Geisser epsilon of (n, k) scores of one within-subject effect (k levels)."""
    n, k = scores.shape
    if k <= 2:
        return 1.0
    # orthonormal contrasts orthogonal to the grand mean
    basis = np.linalg.qr(np.column_stack([np.ones(k), np.eye(k)[:, : k - 1]]))[0][:, 1:]
    s = np.cov(scores @ basis, rowvar=False, ddof=1)
    tr = np.trace(s)
    denom = (k - 1) * np.trace(s @ s)
    return float(tr * tr / denom) if denom > 0 else 1.0


def _effect(name: str, ss: float, df: float, ss_err: float, df_err: float, eps: float) -> Effect:
    ms = ss / df
    ms_err = ss_err / df_err
    if ms_err > 1e-12 * max(1.0, ms):
        F = ms / ms_err
        p = float(stats.f.sf(F, df, df_err))
        p_gg = float(stats.f.sf(F, df * eps, df_err * eps))
    else:
        F, p, p_gg = (float("inf"), 0.0, 0.0) if ms > 0 else (float("nan"), float("nan"), float("nan"))
    eta = ss / (ss + ss_err) if (ss + ss_err) > 0 else float("nan")
    return Effect(name, float(ss), float(df), float(ms), float(ss_err), float(df_err), float(ms_err), float(F),
                  p, float(eta), float(eps), p_gg)


def rm_anova_2way(y: np.ndarray, *, names: tuple[str, str] = ("A", "B")) -> dict[str, Effect]:
    """Two-way repeated-measures ANOVA of ``y[subject, a, b]`` (one score per subject and cell).

    Each effect is tested against its own effect-by-subject interaction:

    * ``SS_A = n b sum_i (m_i.. - m)^2``, error ``SS_AxS = b sum_si (m_si. - m_s - m_i + m)^2``,
      df ``a-1`` and ``(a-1)(n-1)``;
    * likewise for B;
    * ``SS_AB = n sum_ij (m_ij - m_i - m_j + m)^2``, error
      ``SS_ABxS = sum (y - m_ij - m_si - m_sj + m_i + m_j + m_s - m)^2``, df ``(a-1)(b-1)`` and
      ``(a-1)(b-1)(n-1)``.

    Parameters
    ----------
    y : array, shape (n, a, b)
        n >= 2 subjects, a >= 2 and b >= 2 levels; no missing cells.
    names : (str, str), keyword-only
        Names of the two factors; the interaction is ``"A x B"``.

    Returns
    -------
    dict name -> :class:`Effect` for factor A, factor B and the interaction.
    When an error term is zero (every subject shows the same pattern), ``F`` is ``inf``
    (or ``nan`` when the effect is zero too).
    """
    y = np.asarray(y, dtype=np.float64)
    if y.ndim != 3:
        raise ValueError(f"y must be (subjects, a, b), got shape {y.shape}")
    n, a, b = y.shape
    if n < 2 or a < 2 or b < 2:
        raise ValueError(f"need at least 2 subjects and 2 levels of each factor, got {y.shape}")
    if not np.all(np.isfinite(y)):
        raise ValueError("y has missing (non-finite) cells; the design must be complete")
    m = y.mean()
    m_s = y.mean(axis=(1, 2))  # (n,)
    m_a = y.mean(axis=(0, 2))  # (a,)
    m_b = y.mean(axis=(0, 1))  # (b,)
    m_ab = y.mean(axis=0)  # (a, b)
    m_sa = y.mean(axis=2)  # (n, a)
    m_sb = y.mean(axis=1)  # (n, b)
    ss_a = n * b * np.sum((m_a - m) ** 2)
    ss_b = n * a * np.sum((m_b - m) ** 2)
    ss_ab = n * np.sum((m_ab - m_a[:, None] - m_b[None, :] + m) ** 2)
    ss_as = b * np.sum((m_sa - m_s[:, None] - m_a[None, :] + m) ** 2)
    ss_bs = a * np.sum((m_sb - m_s[:, None] - m_b[None, :] + m) ** 2)
    resid = (y - m_ab[None] - m_sa[:, :, None] - m_sb[:, None, :] + m_a[None, :, None] + m_b[None, None, :]
             + m_s[:, None, None] - m)
    ss_abs = np.sum(resid ** 2)
    # interaction scores for the GG epsilon: the (a-1)(b-1) double-contrast space
    ca = np.linalg.qr(np.column_stack([np.ones(a), np.eye(a)[:, : a - 1]]))[0][:, 1:]
    cb = np.linalg.qr(np.column_stack([np.ones(b), np.eye(b)[:, : b - 1]]))[0][:, 1:]
    inter = np.einsum("sij,ip,jq->spq", y, ca, cb).reshape(n, -1)
    if inter.shape[1] > 1:
        s = np.cov(inter, rowvar=False, ddof=1)
        k1 = inter.shape[1]
        denom = k1 * np.trace(s @ s)
        eps_ab = float(np.trace(s) ** 2 / denom) if denom > 0 else 1.0
    else:
        eps_ab = 1.0
    na, nb = names
    return {
        na: _effect(na, ss_a, a - 1, ss_as, (a - 1) * (n - 1), _gg_epsilon(m_sa)),
        nb: _effect(nb, ss_b, b - 1, ss_bs, (b - 1) * (n - 1), _gg_epsilon(m_sb)),
        f"{na} x {nb}": _effect(f"{na} x {nb}", ss_ab, (a - 1) * (b - 1), ss_abs, (a - 1) * (b - 1) * (n - 1),
                                eps_ab),
    }


def mean_se(x: np.ndarray, *, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard error of the mean (``sd(ddof=1) / sqrt(n)``) along ``axis``."""
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[axis]
    mean = x.mean(axis=axis)
    se = x.std(axis=axis, ddof=1) / np.sqrt(n) if n > 1 else np.full_like(mean, np.nan)
    return mean, se
