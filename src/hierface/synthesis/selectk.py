"""Choosing the number of clusters and the appearance energy (thesis Sec. 5.2.2).

:func:`select_k` fits trial models (a :class:`~.gmm.GMM`, or the HMCM's HMM with
``model="hmm"``, Sec. 7.4 / 11.2.1) over a grid of cluster counts and appearance
energies; :func:`find_plateau` reads where the likelihood stops improving, and
:func:`plot_select_k` draws the curves.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np

from hierface.models.gaussian import EnergyPCA
from hierface.models.tracks import as_track_list

from .gmm import GMM
from .hmcm import fit_gaussian_hmm

log = logging.getLogger(__name__)

__all__ = ["select_k", "find_plateau", "plot_select_k"]



# ----------------------------------------------------------------------------
# Sec. 5.2.2: choosing k and the appearance energy
# ----------------------------------------------------------------------------
def select_k(
    A_list: np.ndarray | Sequence[np.ndarray],
    *,
    ks: Sequence[int] = (10, 20, 40, 60, 80, 100, 120, 140),
    energies: Sequence[float] = (0.95, 0.85, 0.75, 0.65, 0.55),
    trials: int = 20,
    time_budget_s: float | None = None,
    model: Literal["gmm", "hmm"] = "gmm",
    random_state: int = 0,
    kmeans_iter: int = 10,
    max_iter: int = 100,
    plateau_tol: float = 0.05,
) -> list[dict[str, Any]]:
    """Trial search for the number of clusters and appearance energy (Sec. 5.2.2).

    For each appearance energy the appearance vectors are reduced by
    :class:`EnergyPCA`; for each ``k``, ``trials`` mixtures (or HMMs, Sec. 7.4)
    are fitted with seeds ``random_state + trial`` and the lowest negative
    log-likelihood is kept with the seed that gave it.

    Parameters
    ----------
    A_list : list of (T_i, d_a) arrays
        50 Hz appearance tracks.
    ks, energies : sequences
        Grid to search (thesis: 20 trials per k; the plateau is reported at
        k = 120, 65 % energy).
    trials : int
        Fits per (energy, k) cell.
    time_budget_s : float or None
        Stop starting new fits once this much wall-clock time has passed; cells
        not reached are absent from the table, and the cell being filled records
        how many trials it completed.
    model : {"gmm", "hmm"}
        ``"hmm"`` fits a full-covariance Gaussian HMM (hmmlearn, scaling) on the
        observation sequences instead, as in Sec. 7.4 / 11.2.1.
    plateau_tol : float
        See :func:`find_plateau`.

    Returns
    -------
    list of dict
        One row per (energy, k): ``energy``, ``n_dims``, ``energy_kept``, ``k``,
        ``trials_done``, ``nll`` (lowest negative total log-likelihood),
        ``nll_per_frame``, ``best_seed``, ``all_nll`` (list) and ``plateau_k``
        (the plateau of that energy's curve, or ``None``).
    """
    A = as_track_list(A_list, name="A_list")
    X = np.concatenate(A)
    lengths = [a.shape[0] for a in A]
    t0 = time.monotonic()
    table: list[dict[str, Any]] = []
    out_of_time = False
    for energy in energies:
        pca = EnergyPCA(energy=float(energy)).fit(X)
        Z = pca.transform(X)
        for k in ks:
            if k > Z.shape[0]:
                log.warning("select_k: skipping k=%d > %d frames", k, Z.shape[0])
                continue
            nlls: list[float] = []
            seeds: list[int] = []
            for trial in range(int(trials)):
                if time_budget_s is not None and time.monotonic() - t0 > time_budget_s:
                    out_of_time = True
                    break
                seed = int(random_state) + trial
                nll = _trial_nll(Z, lengths, k, seed, model=model, kmeans_iter=kmeans_iter, max_iter=max_iter)
                nlls.append(nll)
                seeds.append(seed)
            if nlls:
                best = int(np.argmin(nlls))
                table.append(
                    {
                        "energy": float(energy),
                        "n_dims": pca.n_components,
                        "energy_kept": pca.energy_kept_,
                        "k": int(k),
                        "trials_done": len(nlls),
                        "nll": float(nlls[best]),
                        "nll_per_frame": float(nlls[best] / Z.shape[0]),
                        "best_seed": seeds[best],
                        "all_nll": [float(v) for v in nlls],
                    }
                )
                log.info("select_k energy=%.2f k=%d nll=%.6g (%d trials)", energy, k, nlls[best], len(nlls))
            if out_of_time:
                break
        if out_of_time:
            log.warning("select_k: time budget of %.1f s used up; table is partial", time_budget_s)
            break
    plateaus = find_plateau(table, rel_tol=plateau_tol)
    for row in table:
        row["plateau_k"] = plateaus.get(row["energy"])
    return table


def _trial_nll(
    Z: np.ndarray, lengths: list[int], k: int, seed: int, *, model: str, kmeans_iter: int, max_iter: int
) -> float:
    if model == "gmm":
        return GMM(k, kmeans_iter=kmeans_iter, max_iter=max_iter, random_state=seed).fit(Z).nll_
    if model == "hmm":

        hmm = fit_gaussian_hmm(Z, lengths, n_states=k, n_iter=max_iter, random_state=seed)
        return float(-hmm.score(Z, lengths))
    raise ValueError(f"model must be 'gmm' or 'hmm', got {model!r}")


def find_plateau(table: Sequence[Mapping[str, Any]], *, rel_tol: float = 0.05) -> dict[float, int | None]:
    """Find, per appearance energy, where the NLL-versus-k curve flattens.

    With the curve sorted by ``k``, each step's drop in NLL is expressed as a
    fraction of the whole drop from the smallest to the best ``k``. The plateau
    is the smallest ``k`` after which every further step gains less than
    ``rel_tol`` of that total. ``None`` when the curve has fewer than 3 points.

    Returns
    -------
    dict
        ``{energy: k or None}``.
    """
    out: dict[float, int | None] = {}
    energies = sorted({float(r["energy"]) for r in table}, reverse=True)
    for e in energies:
        rows = sorted((r for r in table if float(r["energy"]) == e), key=lambda r: r["k"])
        if len(rows) < 3:
            out[e] = None
            continue
        ks = [int(r["k"]) for r in rows]
        nll = np.array([float(r["nll"]) for r in rows])
        span = nll[0] - nll.min()
        if span <= 0:
            out[e] = ks[0]
            continue
        drops = (nll[:-1] - nll[1:]) / span  # gain of step i -> i+1
        plateau = ks[-1]
        for i in range(len(ks) - 1):
            if np.all(drops[i:] < rel_tol):
                plateau = ks[i]
                break
        out[e] = plateau
    return out


def plot_select_k(table: Sequence[Mapping[str, Any]], path: str) -> None:
    """Plot negative log-likelihood against ``k``, one line per appearance energy (cf. Fig. 5.2).

    Written with matplotlib's Agg backend to ``path`` (format from the suffix);
    plateau points are marked.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from hierface.io.files import atomic_path

    fig = Figure(figsize=(6.4, 4.2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    energies = sorted({float(r["energy"]) for r in table}, reverse=True)
    for e in energies:
        rows = sorted((r for r in table if float(r["energy"]) == e), key=lambda r: r["k"])
        ks = [r["k"] for r in rows]
        ax.plot(ks, [r["nll"] for r in rows], marker="o", label=f"{100 * e:.0f} % energy")
        pk = rows[0].get("plateau_k") if rows else None
        if pk is not None:
            y = [r["nll"] for r in rows if r["k"] == pk]
            if y:
                ax.plot([pk], y, marker="*", markersize=14, color="k", linestyle="none")
    ax.set_xlabel("number of clusters k")
    ax.set_ylabel("lowest negative log-likelihood")
    ax.set_title("Cluster / energy trials (Sec. 5.2.2); * = plateau")
    ax.legend(fontsize="small")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=str(path).rsplit(".", 1)[-1] if "." in str(path) else "png")
