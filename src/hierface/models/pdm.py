"""Point distribution models and generalised Procrustes alignment (thesis Sec. 4.1.1).

Shapes are ``(P, 2)`` arrays of (x, y) points. A shape vector is the
flattened ``(x0, y0, x1, y1, ...)`` form used by the thesis.

Alignment follows the iterative procedure of Sec. 4.1.1 (after Cootes et al.):

1. translate every shape so its centroid is at the origin;
2. take the first shape as the initial mean estimate ``x0``;
3. align every shape to the current mean by rotation (and, if ``scale=True``,
   scale) - translation is already removed;
4. re-estimate the mean and align it to ``x0``;
5. repeat until the mean changes by less than ``tol`` (relative).

The thesis turns scale alignment **off** for the hierarchical model (so e.g.
eyebrow raising, carried by anchor points, is not normalised away), and that
is the default here. With ``scale=True`` the step "scale the mean so that
``|x0| = 1``" is replaced by fixing the mean's size to the average centroid
size (root sum of squared centred coordinates) of the training shapes, so the
model frame stays in pixel units either way.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from hierface.errors import ModelFileError
from hierface.models.pca import PCAModel, require_array

__all__ = ["Pose", "fit_similarity", "fit_similarity_centred", "align_shapes", "PointDistributionModel", "rotation_matrix"]


def rotation_matrix(theta: float) -> np.ndarray:
    """The 2 x 2 matrix rotating (x, y) by ``theta`` radians (counter-clockwise in a y-up frame)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _as_shape(points: np.ndarray, name: str = "shape") -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"{name} must have shape (P, 2), got {pts.shape}")
    return pts


@dataclass(frozen=True)
class Pose:
    """A similarity transform from the model frame to the image.

    ``image = scale * R(theta) @ p + (tx, ty)`` for every model-frame point ``p``.
    """

    tx: float
    ty: float
    theta: float
    scale: float = 1.0

    @property
    def matrix(self) -> np.ndarray:
        """The 2 x 2 linear part ``scale * R(theta)``."""
        return self.scale * rotation_matrix(self.theta)

    @property
    def translation(self) -> np.ndarray:
        return np.array([self.tx, self.ty])

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Model frame -> image, for points of shape ``(..., 2)``."""
        p = np.asarray(points, dtype=np.float64)
        return p @ self.matrix.T + self.translation

    def invert(self, points: np.ndarray) -> np.ndarray:
        """Image -> model frame, for points of shape ``(..., 2)``."""
        p = np.asarray(points, dtype=np.float64)
        return ((p - self.translation) @ rotation_matrix(self.theta)) / self.scale

    @classmethod
    def identity(cls) -> "Pose":
        return cls(0.0, 0.0, 0.0, 1.0)

    def as_array(self) -> np.ndarray:
        """``(tx, ty, theta, scale)`` as a float64 array."""
        return np.array([self.tx, self.ty, self.theta, self.scale], dtype=np.float64)

    @classmethod
    def from_array(cls, a: np.ndarray) -> "Pose":
        a = np.asarray(a, dtype=np.float64).reshape(-1)
        if a.size not in (3, 4):
            raise ValueError(f"a pose array has 3 or 4 values (tx, ty, theta[, scale]), got {a.size}")
        return cls(float(a[0]), float(a[1]), float(a[2]), float(a[3]) if a.size == 4 else 1.0)


def fit_similarity(src: np.ndarray, dst: np.ndarray, *, scale: bool) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity (or rigid) transform taking ``src`` onto ``dst``.

    Minimises ``sum |s * R @ src_i + t - dst_i|^2`` over a proper rotation
    ``R`` (no reflection), translation ``t`` and, if ``scale``, a scale ``s``
    (otherwise ``s = 1``).

    Parameters
    ----------
    src, dst : (P, 2) arrays of corresponding points.
    scale : bool
        Whether to estimate a scale.

    Returns
    -------
    s : float
    R : (2, 2) rotation matrix
    t : (2,) translation, such that ``dst ~= s * src @ R.T + t``.
    """
    a = _as_shape(src, "src")
    b = _as_shape(dst, "dst")
    if a.shape != b.shape:
        raise ValueError(f"src and dst must have the same shape, got {a.shape} and {b.shape}")
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    return fit_similarity_centred(ma, a - ma, mb, b - mb, scale=scale)


def fit_similarity_centred(ma: np.ndarray, ac: np.ndarray, mb: np.ndarray, bc: np.ndarray, *,
                           scale: bool) -> tuple[float, np.ndarray, np.ndarray]:
    """:func:`fit_similarity` from both sides' means ``ma``, ``mb`` (2,) and centred points ``ac``, ``bc``
    (P, 2), unchecked: for a caller that fits many shapes onto one target and keeps its side."""
    dot = float(np.sum(ac * bc))
    cross = float(np.sum(ac[:, 0] * bc[:, 1] - ac[:, 1] * bc[:, 0]))
    theta = math.atan2(cross, dot) if (dot or cross) else 0.0
    R = rotation_matrix(theta)
    s = 1.0
    if scale:
        na = float(np.sum(ac * ac))
        s = math.hypot(dot, cross) / na if na > 0 else 1.0
    t = mb - s * (R @ ma)
    return s, R, t


def _theta_of(R: np.ndarray) -> float:
    return math.atan2(R[1, 0], R[0, 0])


def align_shapes(
    shapes: np.ndarray, *, scale: bool = False, max_iter: int = 100, tol: float = 1e-7
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised Procrustes alignment of a set of shapes (Sec. 4.1.1).

    Parameters
    ----------
    shapes : (N, P, 2) array
    scale : bool, default False
        Also align scale (the thesis does not, see the module docstring).
    max_iter : int
        Maximum number of mean re-estimations.
    tol : float
        Convergence when ``|mean_new - mean_old| <= tol * |mean_old|``.

    Returns
    -------
    aligned : (N, P, 2) array, every shape centred at the origin and rotated
        (and scaled) onto the mean.
    mean_shape : (P, 2) array, centred at the origin; the average of ``aligned``.
    """
    X = np.asarray(shapes, dtype=np.float64)
    if X.ndim != 3 or X.shape[2] != 2:
        raise ValueError(f"shapes must have shape (N, P, 2), got {X.shape}")
    if X.shape[0] == 0 or X.shape[1] < 2:
        raise ValueError(f"need at least one shape of at least 2 points, got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError("shapes contain NaN or infinite values")
    Xc = X - X.mean(axis=1, keepdims=True)
    sizes = np.sqrt(np.sum(Xc**2, axis=(1, 2)))
    ref_size = float(sizes.mean())
    x0 = Xc[0].copy()
    if scale and sizes[0] > 0:
        x0 *= ref_size / sizes[0]
    mean = x0.copy()
    for _ in range(max_iter):
        aligned = _align_onto(Xc, mean, scale=scale)
        new_mean = aligned.mean(axis=0)
        # align the new mean with x0 (rotation only; the size is fixed below)
        _, R, _ = fit_similarity(new_mean, x0, scale=False)
        new_mean = new_mean @ R.T
        if scale:
            nm = float(np.sqrt(np.sum(new_mean**2)))
            if nm > 0:
                new_mean *= ref_size / nm
        change = float(np.sqrt(np.sum((new_mean - mean) ** 2)))
        ref = float(np.sqrt(np.sum(mean**2))) or 1.0
        mean = new_mean
        if change <= tol * ref:
            break
    # final alignment to the converged mean
    aligned = _align_onto(Xc, mean, scale=scale)
    return aligned, aligned.mean(axis=0)


def _similarities(shapes: np.ndarray, target: np.ndarray, *, scale: bool) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fit_similarity` of every shape of ``shapes`` (N, P, 2) onto ``target`` (P, 2), at once:
    the scales (N,) (ones without ``scale``) and rotation angles (N,)."""
    ac = shapes - shapes.mean(axis=1, keepdims=True)
    bc = target - target.mean(axis=0)
    dot = np.einsum("npk,pk->n", ac, bc)
    cross = ac[:, :, 0] @ bc[:, 1] - ac[:, :, 1] @ bc[:, 0]
    theta = np.arctan2(cross, dot)  # 0 when both are 0, as fit_similarity
    s = np.ones(shapes.shape[0])
    if scale:
        na = np.einsum("npk,npk->n", ac, ac)
        s = np.where(na > 0, np.hypot(dot, cross) / np.where(na > 0, na, 1.0), 1.0)
    return s, theta


def _rotate(points: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Points (N, P, 2) each rotated by its own angle (N,) (``p @ rotation_matrix(theta).T``)."""
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    x, y = points[..., 0], points[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


def _align_onto(Xc: np.ndarray, target: np.ndarray, *, scale: bool) -> np.ndarray:
    """Centred shapes (N, P, 2) rotated (and scaled) onto ``target``, as :func:`fit_similarity` per shape."""
    s, theta = _similarities(Xc, target, scale=scale)
    return s[:, None, None] * _rotate(Xc, theta)


class PointDistributionModel:
    """A PDM: Procrustes-aligned shapes modelled by PCA (eqs 4.3, 4.4).

    Parameters
    ----------
    scale : bool, default False
        Align scale as well as translation and rotation.
    energy : float, default 0.98
        Fraction of the aligned shapes' variance to retain (eq. 4.5).
    frame_scale : float, default 1.0
        Fixed size of the model frame relative to image pixels: shapes are
        scaled by this constant before alignment, and every pose carries
        ``scale = 1 / frame_scale`` (times the fitted scale with ``scale=True``).
        Below 1 it shrinks the reference frames of a large (HD) face, and with
        them every texture model, without normalising any shape change away.

    Attributes
    ----------
    mean_shape_ : (P, 2) float64, the mean aligned shape, centred at the origin.
    pca_ : PCAModel on flattened aligned shapes ``(x0, y0, x1, y1, ...)``.
    """

    mean_shape_: np.ndarray
    pca_: PCAModel

    def __init__(self, *, scale: bool = False, energy: float = 0.98, frame_scale: float = 1.0) -> None:
        if not (np.isfinite(frame_scale) and frame_scale > 0):
            raise ValueError(f"frame_scale must be a positive number, got {frame_scale}")
        self.scale = scale
        self.energy = energy
        self.frame_scale = float(frame_scale)

    @property
    def n_points(self) -> int:
        return int(self.mean_shape_.shape[0])

    @property
    def n_components(self) -> int:
        return self.pca_.n_components

    def fit(self, shapes: np.ndarray) -> "PointDistributionModel":
        """Align ``shapes`` (N, P, 2) and build the PCA model. Returns self."""
        aligned, _ = align_shapes(np.asarray(shapes, dtype=np.float64) * self.frame_scale, scale=self.scale)
        n, p, _ = aligned.shape
        self.pca_ = PCAModel.fit(aligned.reshape(n, 2 * p), energy=self.energy)
        self.mean_shape_ = self.pca_.mean_.reshape(p, 2).copy()
        return self

    def _check_points(self, shape: np.ndarray) -> np.ndarray:
        pts = _as_shape(shape)
        if pts.shape[0] != self.n_points:
            raise ValueError(f"shape has {pts.shape[0]} points but this model has {self.n_points}")
        return pts

    def pose_of(self, shape: np.ndarray) -> Pose:
        """The pose taking the model frame onto ``shape`` (inverse of its alignment to the mean)."""
        pts = self._check_points(shape)
        s, R, _ = fit_similarity(pts, self.mean_shape_, scale=self.scale)
        if not self.scale:
            s = self.frame_scale
        c = pts.mean(axis=0)
        return Pose(float(c[0]), float(c[1]), -_theta_of(R), 1.0 / s)

    def encode(self, shape: np.ndarray) -> tuple[np.ndarray, Pose]:
        """Shape parameters and pose of an image shape.

        The shape is aligned to the mean exactly as in training (translation +
        rotation, + scale if enabled); ``b = P^T (x_aligned - x_bar)`` (4.4).

        Returns
        -------
        b : (k,) float64
        pose : Pose with ``shape ~= pose.apply(decode(b))``.
        """
        pose = self.pose_of(shape)
        model_pts = pose.invert(np.asarray(shape, dtype=np.float64))
        return self.pca_.project(model_pts.reshape(-1)), pose

    def encode_many(self, shapes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Encode (N, P, 2) shapes: returns ``b`` (N, k) and poses (N, 4) as ``(tx, ty, theta, scale)``."""
        S = np.asarray(shapes, dtype=np.float64)
        if S.ndim != 3:
            raise ValueError(f"shapes must have shape (N, P, 2), got {S.shape}")
        if S.shape[1:] != (self.n_points, 2):
            raise ValueError(f"shapes have {S.shape[1]} points but this model has {self.n_points}")
        # :meth:`encode` of every shape at once
        s, theta = _similarities(S, self.mean_shape_, scale=self.scale)
        if not self.scale:
            s = np.full(S.shape[0], self.frame_scale)
        rot = -np.arctan2(np.sin(theta), np.cos(theta))  # the pose's angle, as Pose.theta from the fitted R
        centre = S.mean(axis=1)
        model_pts = _rotate(S - centre[:, None, :], -rot) * s[:, None, None]
        poses = np.column_stack([centre, rot, 1.0 / s])
        return self.pca_.project(model_pts.reshape(S.shape[0], -1)), poses

    def decode(self, b: np.ndarray, pose: Pose | None = None) -> np.ndarray:
        """Shape ``x = x_bar + P b`` (4.3) as (P, 2), mapped by ``pose`` if given."""
        pts = self.pca_.reconstruct(np.asarray(b, dtype=np.float64)).reshape(-1, 2)
        return pts if pose is None else pose.apply(pts)

    # ------------------------------------------------------------------ serialisation

    def to_arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        """Named arrays: ``{prefix}scale`` (), ``{prefix}energy`` () and ``{prefix}pca.*``."""
        out = {
            f"{prefix}scale": np.asarray(bool(self.scale)),
            f"{prefix}energy": np.asarray(float(self.energy)),
        }
        if self.frame_scale != 1.0:
            out[f"{prefix}frame_scale"] = np.asarray(self.frame_scale)
        out.update(self.pca_.to_arrays(prefix + "pca."))
        return out

    @classmethod
    def from_arrays(
        cls, arrays: Mapping[str, np.ndarray], prefix: str = "", *, source: str = ""
    ) -> "PointDistributionModel":
        """Rebuild a PDM from :meth:`to_arrays` output, checking shapes (:class:`ModelFileError`)."""
        sc = require_array(arrays, f"{prefix}scale", (), source=source, dtype_kind="biu")
        en = require_array(arrays, f"{prefix}energy", (), source=source)
        pca = PCAModel.from_arrays(arrays, prefix + "pca.", source=source)
        if pca.n_features % 2:
            raise ModelFileError(
                f"{source or 'model arrays'}: array {prefix + 'pca.mean'!r} has shape {pca.mean_.shape}, "
                "expected an even length (x, y pairs)"
            )
        fs = float(require_array(arrays, f"{prefix}frame_scale", (), source=source)) \
            if f"{prefix}frame_scale" in arrays else 1.0
        if not (np.isfinite(fs) and 0 < fs <= 1):
            raise ModelFileError(f"{source or 'model arrays'}: {prefix}frame_scale is {fs}, expected 0 < value <= 1")
        model = cls(scale=bool(sc), energy=float(en), frame_scale=fs)
        model.pca_ = pca
        model.mean_shape_ = pca.mean_.reshape(-1, 2).copy()
        return model

    def __repr__(self) -> str:
        if not hasattr(self, "pca_"):
            return f"PointDistributionModel(scale={self.scale}, energy={self.energy})"
        return f"PointDistributionModel(P={self.n_points}, k={self.n_components}, scale={self.scale})"
