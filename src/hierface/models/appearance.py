"""The combined shape + texture appearance model (thesis Sec. 4.1.3, eqs 4.8-4.14).

Given shape parameters ``b_x`` (from a PDM) and texture parameters ``b_g``
(from a grey-level model) of the same ``N`` training images:

* ``W = r I``, the sums over the *retained* eigenvalues of the two models.
  The thesis's text says ``W`` "scales the parameters b_x to lie within the
  same range as the parameters b_g", which needs ``r = sqrt(sum lambda_g /
  sum lambda_x)`` (Cootes et al.'s definition: then ``W b_x`` and ``b_g``
  carry equal total variance). Eq. (4.9) is printed the other way up,
  ``r = sqrt(sum lambda_x / sum lambda_g)``, which on real data puts > 99.9 %
  of the combined variance in the shape part and leaves a texture-blind
  appearance model. The default follows the text (``weighting="balanced"``);
  ``weighting="thesis_printed"`` reproduces (4.9) as printed;
* PCA of ``b = [W b_x; b_g]`` (4.8) gives ``b = Q c`` (4.10) with
  ``Q = [Q_x; Q_g]`` (4.11). As the thesis notes, ``b`` has zero mean (both
  parameter sets are projections of their own training data), so this PCA has
  no mean offset: it is computed about the origin;
* ``x = x_bar + P_x W^-1 Q_x c`` (4.12), ``g = g_bar + P_g Q_g c`` (4.13),
  ``c = Q^T b`` (4.14).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from hierface.errors import ModelFileError
from hierface.models.pca import PCAModel, n_components_for_energy, require_array

__all__ = ["AppearanceModel", "shape_weight"]


WEIGHTINGS = ("balanced", "thesis_printed")


def shape_weight(shape_eigenvalues: np.ndarray, texture_eigenvalues: np.ndarray, *,
                 weighting: str = "balanced") -> float:
    """The shape weight ``r`` of ``W = r I`` (Sec. 4.1.3).

    ``"balanced"``: ``r = sqrt(sum lambda_g / sum lambda_x)``, so ``r b_x`` has the
    same total variance as ``b_g`` (what the thesis's text asks for);
    ``"thesis_printed"``: ``r = sqrt(sum lambda_x / sum lambda_g)``, eq. (4.9) as printed.
    """
    sx = float(np.sum(shape_eigenvalues))
    sg = float(np.sum(texture_eigenvalues))
    if sx <= 0 or sg <= 0:
        raise ValueError("shape and texture models need positive total variance to weight them (eq. 4.9)")
    if weighting == "balanced":
        return float(np.sqrt(sg / sx))
    if weighting == "thesis_printed":
        return float(np.sqrt(sx / sg))
    raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")


class AppearanceModel:
    """Combined appearance model ``b = Q c``.

    Attributes
    ----------
    r_ : float, the shape weight (see :func:`shape_weight`); ``W = r_ I``.
    Q_ : (kx + kg, t) orthonormal columns; ``Q_x = Q_[:kx]``, ``Q_g = Q_[kx:]``.
    eigenvalues_ : (t,) variances of ``c`` (divisor ``N - 1``).
    n_samples_ : int
    shape_pca_, texture_pca_ : the PCA models ``P_x`` and ``P_g`` (may be None
        when only parameters are needed; then ``decode_shape``/``decode_texture``
        are unavailable).
    """

    def __init__(
        self,
        r: float,
        Q: np.ndarray,
        eigenvalues: np.ndarray,
        n_shape: int,
        *,
        n_samples: int = 0,
        total_variance: float | None = None,
        shape_pca: PCAModel | None = None,
        texture_pca: PCAModel | None = None,
    ) -> None:
        Q = np.asarray(Q, dtype=np.float64)
        eig = np.asarray(eigenvalues, dtype=np.float64).reshape(-1)
        if Q.ndim != 2 or Q.shape[1] != eig.size or not 0 <= n_shape <= Q.shape[0]:
            raise ValueError(f"inconsistent appearance model: Q {Q.shape}, {eig.size} eigenvalues, kx={n_shape}")
        self.r_ = float(r)
        self.Q_ = Q
        self.eigenvalues_ = eig
        self.n_shape_ = int(n_shape)
        self.n_samples_ = int(n_samples)
        self.total_variance_ = float(eig.sum() if total_variance is None else total_variance)
        self.shape_pca_ = shape_pca
        self.texture_pca_ = texture_pca
        if shape_pca is not None and shape_pca.n_components != self.n_shape_:
            raise ValueError(f"shape PCA has {shape_pca.n_components} components, Q_x has {self.n_shape_} rows")
        if texture_pca is not None and texture_pca.n_components != self.n_texture_:
            raise ValueError(f"texture PCA has {texture_pca.n_components} components, Q_g has {self.n_texture_} rows")

    # ------------------------------------------------------------------ construction

    @classmethod
    def fit(
        cls,
        shape_params: np.ndarray,
        texture_params: np.ndarray,
        *,
        shape_pca: PCAModel,
        texture_pca: PCAModel,
        energy: float | None = 0.98,
        n_components: int | None = None,
        weighting: str = "balanced",
    ) -> "AppearanceModel":
        """Build the model from per-image parameters.

        Parameters
        ----------
        shape_params : (N, kx) ``b_x`` of the training images.
        texture_params : (N, kg) ``b_g`` of the same images, same order.
        shape_pca, texture_pca : the models that produced them (their retained
            eigenvalues give ``r``; kept for :meth:`decode_shape`/:meth:`decode_texture`).
        energy : fraction of the variance of ``b`` to retain (default 0.98).
        n_components : optional cap on the number of appearance parameters.
        weighting : ``"balanced"`` (default) or ``"thesis_printed"``; see :func:`shape_weight`.
        """
        bx = np.asarray(shape_params, dtype=np.float64)
        bg = np.asarray(texture_params, dtype=np.float64)
        if bx.ndim != 2 or bg.ndim != 2 or bx.shape[0] != bg.shape[0]:
            raise ValueError(f"need (N, kx) and (N, kg) parameters for the same N, got {bx.shape} and {bg.shape}")
        if bx.shape[1] != shape_pca.n_components or bg.shape[1] != texture_pca.n_components:
            raise ValueError(
                f"parameters have {bx.shape[1]} and {bg.shape[1]} columns but the models have "
                f"{shape_pca.n_components} and {texture_pca.n_components} components"
            )
        n = bx.shape[0]
        if n < 2:
            raise ValueError("need at least 2 training images")
        r = shape_weight(shape_pca.eigenvalues_, texture_pca.eigenvalues_, weighting=weighting)
        B = np.hstack([r * bx, bg])
        # PCA about the origin: b has zero mean by construction (Sec. 4.1.3)
        _, s, Vt = np.linalg.svd(B, full_matrices=False)
        return cls._from_spectrum(r, s**2, Vt.T, float(np.sum(B * B)), n, shape_pca=shape_pca,
                                  texture_pca=texture_pca, energy=energy, n_components=n_components)

    @classmethod
    def from_scatter(
        cls,
        scatter: np.ndarray,
        n_samples: int,
        *,
        shape_weight_r: float,
        shape_pca: PCAModel,
        texture_pca: PCAModel,
        energy: float | None = 0.98,
        n_components: int | None = None,
    ) -> "AppearanceModel":
        """Build the model from the scatter ``B^T B`` of the rows ``b = [r b_x; b_g]`` (accumulated in chunks).

        The same model as :meth:`fit` on those rows (eigenvectors of the scatter instead of an SVD
        of the data), for training sets whose parameters are never all in memory at once.
        ``shape_weight_r`` is the ``r`` the rows were built with (:func:`shape_weight`).
        """
        S = np.asarray(scatter, dtype=np.float64)
        kx, kg = shape_pca.n_components, texture_pca.n_components
        if S.shape != (kx + kg, kx + kg):
            raise ValueError(f"scatter has shape {S.shape}, expected ({kx + kg}, {kx + kg})")
        if n_samples < 2:
            raise ValueError("need at least 2 training images")
        w, V = np.linalg.eigh(0.5 * (S + S.T))
        w, V = np.maximum(w[::-1], 0.0), V[:, ::-1]
        return cls._from_spectrum(float(shape_weight_r), w, V, float(np.trace(S)), int(n_samples),
                                  shape_pca=shape_pca, texture_pca=texture_pca, energy=energy,
                                  n_components=n_components)

    @classmethod
    def _from_spectrum(cls, r: float, scatter_eig: np.ndarray, V: np.ndarray, total_scatter: float, n: int, *,
                       shape_pca: PCAModel, texture_pca: PCAModel, energy: float | None,
                       n_components: int | None) -> "AppearanceModel":
        """Truncate (energy / count) the scatter's eigenpairs and fix the signs; ``V`` columns are eigenvectors."""
        lam = scatter_eig / (n - 1)
        total = total_scatter / (n - 1)
        keep = int(np.count_nonzero(lam > 1e-12 * (lam[0] if lam.size else 0.0)))
        if energy is not None:
            keep = min(keep, n_components_for_energy(lam[:keep], energy, total))
        if n_components is not None:
            keep = min(keep, int(n_components))
        Q = V[:, :keep]
        # deterministic signs: largest-magnitude entry of each column positive
        if keep:
            idx = np.argmax(np.abs(Q), axis=0)
            Q = Q * np.sign(Q[idx, np.arange(keep)])
        return cls(
            r,
            Q,
            lam[:keep],
            shape_pca.n_components,
            n_samples=n,
            total_variance=total,
            shape_pca=shape_pca,
            texture_pca=texture_pca,
        )

    # ------------------------------------------------------------------ properties

    @property
    def n_components(self) -> int:
        return int(self.eigenvalues_.size)

    @property
    def n_texture_(self) -> int:
        return int(self.Q_.shape[0] - self.n_shape_)

    @property
    def Q_x(self) -> np.ndarray:
        return self.Q_[: self.n_shape_]

    @property
    def Q_g(self) -> np.ndarray:
        return self.Q_[self.n_shape_ :]

    @property
    def std_(self) -> np.ndarray:
        return np.sqrt(np.maximum(self.eigenvalues_, 0.0))

    # ------------------------------------------------------------------ use

    def encode(self, b_x: np.ndarray, b_g: np.ndarray) -> np.ndarray:
        """``c = Q^T [W b_x; b_g]`` (4.14); (kx,), (kg,) -> (t,) or batched (N, .) -> (N, t)."""
        bx = np.asarray(b_x, dtype=np.float64)
        bg = np.asarray(b_g, dtype=np.float64)
        if bx.shape[-1] != self.n_shape_ or bg.shape[-1] != self.n_texture_:
            raise ValueError(
                f"expected {self.n_shape_} shape and {self.n_texture_} texture parameters, "
                f"got shapes {bx.shape} and {bg.shape}"
            )
        return np.concatenate([self.r_ * bx, bg], axis=-1) @ self.Q_

    def decode(self, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(b_x, b_g) = (W^-1 Q_x c, Q_g c)`` (from 4.10-4.13); (t,) or (N, t)."""
        c = np.asarray(c, dtype=np.float64)
        if c.shape[-1] != self.n_components:
            raise ValueError(f"expected {self.n_components} appearance parameters, got shape {c.shape}")
        b = c @ self.Q_.T
        return b[..., : self.n_shape_] / self.r_, b[..., self.n_shape_ :]

    def decode_shape(self, c: np.ndarray) -> np.ndarray:
        """Shape vector ``x = x_bar + P_x W^-1 Q_x c`` (4.12), flattened (x0, y0, ...)."""
        if self.shape_pca_ is None:
            raise ValueError("this appearance model was loaded without its shape PCA")
        return self.shape_pca_.reconstruct(self.decode(c)[0])

    def decode_texture(self, c: np.ndarray) -> np.ndarray:
        """Texture vector ``g = g_bar + P_g Q_g c`` (4.13), in the texture model's (normalised) units."""
        if self.texture_pca_ is None:
            raise ValueError("this appearance model was loaded without its texture PCA")
        return self.texture_pca_.reconstruct(self.decode(c)[1])

    def encode_vectors(self, x: np.ndarray, g: np.ndarray) -> np.ndarray:
        """``c`` from a model-frame shape vector and a normalised texture vector."""
        if self.shape_pca_ is None or self.texture_pca_ is None:
            raise ValueError("this appearance model was loaded without its shape/texture PCA")
        return self.encode(self.shape_pca_.project(x), self.texture_pca_.project(g))

    def clamp(self, c: np.ndarray, k_sd: float = 3.0) -> np.ndarray:
        """Clip each appearance parameter to ``+-k_sd`` standard deviations."""
        c = np.asarray(c, dtype=np.float64)
        lim = k_sd * self.std_
        return np.clip(c, -lim, lim)

    # ------------------------------------------------------------------ serialisation

    def to_arrays(self, prefix: str = "", *, include_submodels: bool = True) -> dict[str, np.ndarray]:
        """``{prefix}r`` (), ``{prefix}Q`` (kx+kg, t), ``{prefix}eigenvalues`` (t,),
        ``{prefix}n_shape`` (), ``{prefix}n_samples`` (), ``{prefix}total_variance`` ()
        and, if ``include_submodels``, ``{prefix}shape_pca.*`` and ``{prefix}texture_pca.*``."""
        out = {
            f"{prefix}r": np.asarray(self.r_),
            f"{prefix}Q": self.Q_,
            f"{prefix}eigenvalues": self.eigenvalues_,
            f"{prefix}n_shape": np.asarray(self.n_shape_, dtype=np.int64),
            f"{prefix}n_samples": np.asarray(self.n_samples_, dtype=np.int64),
            f"{prefix}total_variance": np.asarray(self.total_variance_),
        }
        if include_submodels:
            if self.shape_pca_ is not None:
                out.update(self.shape_pca_.to_arrays(prefix + "shape_pca."))
            if self.texture_pca_ is not None:
                out.update(self.texture_pca_.to_arrays(prefix + "texture_pca."))
        return out

    @classmethod
    def from_arrays(
        cls,
        arrays: Mapping[str, np.ndarray],
        prefix: str = "",
        *,
        source: str = "",
        shape_pca: PCAModel | None = None,
        texture_pca: PCAModel | None = None,
    ) -> "AppearanceModel":
        """Rebuild from :meth:`to_arrays` output, checking shapes (:class:`ModelFileError`).

        The shape/texture PCA models are taken from the arguments if given,
        else from ``{prefix}shape_pca.*``/``{prefix}texture_pca.*`` when present.
        """
        src = source or "model arrays"
        r = require_array(arrays, f"{prefix}r", (), source=source)
        eig = require_array(arrays, f"{prefix}eigenvalues", (None,), source=source)
        Q = require_array(arrays, f"{prefix}Q", (None, eig.shape[0]), source=source)
        kx = int(require_array(arrays, f"{prefix}n_shape", (), source=source, dtype_kind="iu"))
        n = int(require_array(arrays, f"{prefix}n_samples", (), source=source, dtype_kind="iu"))
        tv = float(require_array(arrays, f"{prefix}total_variance", (), source=source))
        if not 0 <= kx <= Q.shape[0]:
            raise ModelFileError(f"{src}: array {prefix + 'n_shape'!r} is {kx} but {prefix + 'Q'!r} has {Q.shape[0]} rows")
        if float(r) <= 0:
            raise ModelFileError(f"{src}: array {prefix + 'r'!r} is {float(r)}, expected a positive weight")
        if shape_pca is None and f"{prefix}shape_pca.mean" in arrays:
            shape_pca = PCAModel.from_arrays(arrays, prefix + "shape_pca.", source=source)
        if texture_pca is None and f"{prefix}texture_pca.mean" in arrays:
            texture_pca = PCAModel.from_arrays(arrays, prefix + "texture_pca.", source=source)
        if shape_pca is not None and shape_pca.n_components != kx:
            raise ModelFileError(
                f"{src}: array {prefix + 'Q'!r} has {kx} shape rows but the shape PCA has {shape_pca.n_components} components"
            )
        if texture_pca is not None and texture_pca.n_components != Q.shape[0] - kx:
            raise ModelFileError(
                f"{src}: array {prefix + 'Q'!r} has {Q.shape[0] - kx} texture rows but the texture PCA has "
                f"{texture_pca.n_components} components"
            )
        return cls(
            float(r), Q, eig, kx, n_samples=n, total_variance=tv, shape_pca=shape_pca, texture_pca=texture_pca
        )

    def __repr__(self) -> str:
        return f"AppearanceModel(kx={self.n_shape_}, kg={self.n_texture_}, t={self.n_components}, r={self.r_:.4g})"
