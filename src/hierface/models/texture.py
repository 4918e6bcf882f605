"""Shape-free textures: photometric normalisation and the grey-level model (thesis Sec. 4.1.2).

Photometric normalisation (after Cootes et al., as listed in Sec. 4.1.2)
removes a global gain and offset from each texture vector ``g`` of ``n``
elements:

1. take one training texture as the first estimate of the mean ``g_bar``;
2. for each texture, ``alpha = g . g_bar`` and ``beta = (g . 1) / n``, and
   ``g_norm = (g - beta 1) / alpha``;
3. re-estimate the mean from the normalised textures;
4. repeat from 2 until the mean converges.

The thesis leaves the mean's own scale implicit; as in Cootes' formulation
the mean estimate is standardised after every step to zero mean (``g_bar . 1
= 0``) and **unit norm** (``|g_bar| = 1``), which makes ``alpha = g . g_bar``
the least-squares gain: a texture ``g = a g_bar + b 1`` normalises to exactly
``g_bar`` with ``alpha = a``, ``beta = b``. Normalised textures therefore have
elements of order ``1 / sqrt(n)``. Each texture's ``(alpha, beta)`` is kept so
it can be denormalised (``g = alpha g_norm + beta 1``) for display.

:class:`GreyLevelModel` is PCA of normalised textures (eqs 4.6, 4.7).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

import numpy as np

from hierface.errors import ModelFileError
from hierface.models.pca import PCAModel, require_array

__all__ = ["normalise_textures", "normalise_texture", "denormalise_texture", "GreyLevelModel"]

log = logging.getLogger(__name__)


def _standardise(g: np.ndarray) -> np.ndarray:
    g = g - g.mean()
    nrm = float(np.linalg.norm(g))
    if nrm == 0:
        raise ValueError("cannot normalise textures: the mean texture estimate is flat (all elements equal)")
    return g / nrm


def normalise_texture(g: np.ndarray, mean: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Normalise one texture (or (N, n) textures) against a standardised mean.

    Returns ``(g_norm, alpha, beta)`` with ``g_norm = (g - beta) / alpha``,
    ``alpha = g . mean``, ``beta = mean(g)``; for 2-D input alpha and beta
    are (N,) arrays.
    """
    G = np.asarray(g, dtype=np.float64)
    mean = np.asarray(mean, dtype=np.float64)
    if G.shape[-1] != mean.size:
        raise ValueError(f"texture has {G.shape[-1]} elements but the mean texture has {mean.size}")
    beta = G.mean(axis=-1)
    alpha = G @ mean
    if np.any(np.abs(alpha) < 1e-300):
        raise ValueError("a texture is orthogonal to the mean texture (alpha = 0) and cannot be normalised")
    norm = (G - np.expand_dims(beta, -1)) / np.expand_dims(alpha, -1)
    if G.ndim == 1:
        return norm, float(alpha), float(beta)
    return norm, alpha, beta


def denormalise_texture(g_norm: np.ndarray, alpha: float | np.ndarray, beta: float | np.ndarray) -> np.ndarray:
    """Invert :func:`normalise_texture`: ``g = alpha * g_norm + beta``."""
    g = np.asarray(g_norm, dtype=np.float64)
    a = np.asarray(alpha, dtype=np.float64)
    b = np.asarray(beta, dtype=np.float64)
    if g.ndim == 2:
        a, b = np.reshape(a, (-1, 1)), np.reshape(b, (-1, 1))
    return a * g + b


def normalise_textures(
    textures: np.ndarray, *, max_iter: int = 50, tol: float = 1e-10
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Iterative photometric normalisation of a texture set (Sec. 4.1.2).

    Parameters
    ----------
    textures : (N, n) array
    max_iter : maximum mean re-estimations.
    tol : converged when ``|g_bar_new - g_bar| < tol`` (both have unit norm).

    Returns
    -------
    normalised : (N, n) float64
    mean : (n,) the standardised mean texture (zero mean, unit norm)
    alpha, beta : (N,) per-texture gain and offset.
    """
    G = np.asarray(textures, dtype=np.float64)
    if G.ndim != 2 or G.shape[0] == 0 or G.shape[1] < 2:
        raise ValueError(f"textures must have shape (N, n) with n >= 2, got {G.shape}")
    mean = _standardise(G[0])
    for it in range(max_iter):
        norm, alpha, beta = normalise_texture(G, mean)
        new = _standardise(norm.mean(axis=0))
        change = float(np.linalg.norm(new - mean))
        mean = new
        if change < tol:
            log.debug("texture normalisation converged after %d iterations", it + 1)
            break
    norm, alpha, beta = normalise_texture(G, mean)
    return norm, mean, alpha, beta


class GreyLevelModel:
    """The grey-level model (GLM): PCA of photometrically normalised textures.

    Parameters
    ----------
    energy : float, default 0.98
        Fraction of variance retained (eq. 4.5).
    normalise : bool, default True
        Apply photometric normalisation (off for e.g. hue/saturation signals).
    chunk_size : int, optional
        Build the PCA from chunks merged by eigenspace addition (App. A.1.3).
    max_iter, tol : normalisation iteration controls.

    Attributes
    ----------
    pca_ : PCAModel of the (normalised) textures.
    mean_texture_ : (n,) standardised mean used for normalisation (normalise=True).
    alphas_, betas_ : (N,) training gains/offsets; their means are the default
        for denormalising synthesised textures.
    """

    pca_: PCAModel
    mean_texture_: np.ndarray
    alphas_: np.ndarray
    betas_: np.ndarray

    def __init__(
        self,
        *,
        energy: float = 0.98,
        normalise: bool = True,
        chunk_size: int | None = None,
        max_iter: int = 50,
        tol: float = 1e-10,
    ) -> None:
        self.energy = energy
        self.normalise = normalise
        self.chunk_size = chunk_size
        self.max_iter = max_iter
        self.tol = tol

    def fit(self, textures: np.ndarray) -> "GreyLevelModel":
        """Normalise ``textures`` (N, n) and fit the PCA. Returns self."""
        G = np.asarray(textures, dtype=np.float64)
        if self.normalise:
            G, self.mean_texture_, self.alphas_, self.betas_ = normalise_textures(
                G, max_iter=self.max_iter, tol=self.tol
            )
        else:
            if G.ndim != 2:
                raise ValueError(f"textures must have shape (N, n), got {G.shape}")
            self.mean_texture_ = np.zeros(G.shape[1])
            self.alphas_ = np.ones(G.shape[0])
            self.betas_ = np.zeros(G.shape[0])
        self.pca_ = PCAModel.fit(G, energy=self.energy, chunk_size=self.chunk_size)
        return self

    @property
    def n_components(self) -> int:
        return self.pca_.n_components

    @property
    def default_alpha(self) -> float:
        return float(np.mean(self.alphas_))

    @property
    def default_beta(self) -> float:
        return float(np.mean(self.betas_))

    def normalise_texture(self, g: np.ndarray) -> tuple[np.ndarray, np.ndarray | float, np.ndarray | float]:
        """``(g_norm, alpha, beta)`` for texture(s) ``g`` against the model's mean."""
        if not self.normalise:
            G = np.asarray(g, dtype=np.float64)
            one = 1.0 if G.ndim == 1 else np.ones(G.shape[0])
            return G, one, 0.0 * one
        return normalise_texture(g, self.mean_texture_)

    def encode(self, g: np.ndarray) -> tuple[np.ndarray, np.ndarray | float, np.ndarray | float]:
        """Texture parameters ``b_g = P_g^T (g_norm - g_bar)`` (4.7) and ``(alpha, beta)``."""
        norm, alpha, beta = self.normalise_texture(g)
        return self.pca_.project(norm), alpha, beta

    def decode(
        self, b: np.ndarray, alpha: float | np.ndarray | None = None, beta: float | np.ndarray | None = None
    ) -> np.ndarray:
        """Texture ``g = alpha (g_bar + P_g b) + beta`` (4.6, denormalised).

        ``alpha``/``beta`` default to the training means, giving a texture in
        the units of the training data for display.
        """
        norm = self.pca_.reconstruct(b)
        a = self.default_alpha if alpha is None else alpha
        c = self.default_beta if beta is None else beta
        return denormalise_texture(norm, a, c)

    def to_arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        """``{prefix}normalise`` (), ``{prefix}mean_texture`` (n,), ``{prefix}alphas``/``betas`` (N,), ``{prefix}pca.*``."""
        out = {
            f"{prefix}normalise": np.asarray(bool(self.normalise)),
            f"{prefix}energy": np.asarray(float(self.energy)),
            f"{prefix}mean_texture": self.mean_texture_,
            f"{prefix}alphas": self.alphas_,
            f"{prefix}betas": self.betas_,
        }
        out.update(self.pca_.to_arrays(prefix + "pca."))
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], prefix: str = "", *, source: str = "") -> "GreyLevelModel":
        """Rebuild from :meth:`to_arrays` output, checking shapes (:class:`ModelFileError`)."""
        pca = PCAModel.from_arrays(arrays, prefix + "pca.", source=source)
        n = pca.n_features
        norm = require_array(arrays, f"{prefix}normalise", (), source=source, dtype_kind="biu")
        energy = require_array(arrays, f"{prefix}energy", (), source=source)
        mean = require_array(arrays, f"{prefix}mean_texture", (n,), source=source)
        alphas = require_array(arrays, f"{prefix}alphas", (None,), source=source)
        betas = require_array(arrays, f"{prefix}betas", (alphas.shape[0],), source=source)
        if alphas.shape[0] == 0:
            raise ModelFileError(f"{source or 'model arrays'}: array {prefix + 'alphas'!r} is empty; rebuild the model")
        model = cls(energy=float(energy), normalise=bool(norm))
        model.pca_, model.mean_texture_, model.alphas_, model.betas_ = pca, mean, alphas, betas
        return model
