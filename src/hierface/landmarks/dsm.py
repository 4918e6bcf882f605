"""The thesis's modified downhill-simplex (DSM) landmark tracker (Sec. 4.3.1-4.3.2).

Per facial region (:mod:`hierface.landmarks.regions`) the tracker holds

* a point distribution model (PDM, Sec. 4.1.1) of the region's landmarks;
* a *global profile model*: PCA (eq. 4.15) of the concatenation of ``r x r``
  square grey-level patches sampled around every landmark of the region and
  raster-scanned (Sec. 4.3.2 step 3b -- the thesis's "square based texture
  sampling scheme", replacing Luettin's profiles normal to the contour);
* ``k`` alternative starting shapes: the training shape parameters closest to
  the ``k`` centres of a (seeded) k-means clustering of all training shape
  parameters (Sec. 4.3.2, "chosen using a k-means search").

Tracking one region in one frame minimises the error (eqs 4.16, 4.17)::

    E = (p_Im - p_bar)^T (p_Im - p_bar) - b_Im^T b_Im,   b_Im = P_p^T (p_Im - p_bar)

-- the squared distance of the sampled profile vector ``p_Im`` from the
profile model's subspace -- over the region's shape parameters ``b_x``
(clamped to +-``k_sd`` standard deviations) and pose ``(tx, ty, theta,
scale)`` with Nelder-Mead (``scipy.optimize.minimize``). Following steps 1-6
of Sec. 4.3.2 the search is run from the previous frame's solution and from
each of the ``k`` alternative shapes (placed at the previous frame's pose);
if a ``hint`` is given (e.g. a face detector's landmarks for the frame) it is
one more start. The lowest ``E`` wins.

Details the thesis leaves open, as implemented here
---------------------------------------------------
* Images are converted to grey float32 in ``[0, 1]`` (ITU-R 601 luma of RGB).
* Patches are sampled bilinearly with ``cv2.remap`` (border pixels
  replicated). OpenCV's bilinear interpolation uses 1/32-pixel fixed-point
  weights, so positions are effectively quantised to 1/32 px -- far below the
  tracking accuracy. Patch pixel ``(i, j)`` of a landmark at ``q`` is sampled
  at ``q + scale * R(theta) @ (u_j, u_i)``, i.e. the square turns and scales
  with the region's pose (training patches use each training shape's pose),
  with ``u = -(r-1)/2, -(r-1)/2 + patch_step, ...`` up to ``(r-1)/2``.
  ``patch_step > 1`` samples the same ``r x r`` square on a coarser grid
  (``ceil(r / patch_step)^2`` samples instead of ``r^2``): much faster, a
  little less accurate.
* Nelder-Mead works in normalised units: shape parameters in standard
  deviations, translation in pixels, rotation in units of 0.02 rad and scale
  in units of 1 %. The initial simplex steps are ``SIMPLEX_STEPS``; each start
  is capped at ``max_iter`` iterations (``2 * max_iter`` error evaluations)
  and stops earlier when the simplex is smaller than 0.05 units and its ``E``
  values agree within ``1e-4`` relative.
* The shared points of several regions are combined by
  :func:`hierface.landmarks.regions.combine_regions` (``combine``).

Two uses
--------
*Refinement of a detector*: ``fit`` on a subset of frames with the
detector's landmarks, then ``track(frames, init=det[0], hints=det)``.
*Standalone*: :meth:`DSMTracker.bootstrap` from a few labelled frames.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from scipy.optimize import minimize

from hierface.errors import InputFileError, LandmarkError, ModelFileError
from hierface.io.files import read_json, read_npz, write_json, write_npz
from hierface.landmarks.regions import (
    Region,
    check_regions,
    combine_regions,
    default_regions,
    with_params,
)
from hierface.models.pca import PCAModel
from hierface.models.pdm import PointDistributionModel

__all__ = ["DSMTracker", "to_gray", "patch_offsets", "sample_patches", "profile_error", "FORMAT_NAME"]

log = logging.getLogger(__name__)

N_POINTS = 68
FORMAT_NAME = "hierface.dsm_tracker"
FORMAT_VERSION = 1

THETA_UNIT = 0.02  # radians per optimiser unit
SCALE_UNIT = 0.01  # relative scale per optimiser unit
#: initial Nelder-Mead simplex steps, in optimiser units: shape (s.d.), tx, ty (px), theta, scale.
SIMPLEX_STEPS = {"shape": 0.5, "tx": 2.0, "ty": 2.0, "theta": 2.5, "scale": 3.0}
_XATOL = 0.05
_FATOL_REL = 1e-4
_SCALE_LIMITS = (0.5, 2.0)


# ----------------------------------------------------------------------------- helpers


def to_gray(image: np.ndarray) -> np.ndarray:
    """Grey float32 image in ``[0, 1]`` from ``(H, W, 3)`` RGB or ``(H, W)`` grey.

    ``uint8`` input is divided by 255; float input is taken as already in ``[0, 1]``.
    """
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 3:
        if img.dtype == np.uint8:
            return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32) / np.float32(255.0)
        f = img.astype(np.float32)
        return (0.299 * f[..., 0] + 0.587 * f[..., 1] + 0.114 * f[..., 2]).astype(np.float32)
    if img.ndim == 2:
        if img.dtype == np.uint8:
            return img.astype(np.float32) / np.float32(255.0)
        return img.astype(np.float32)
    raise LandmarkError(f"image has shape {img.shape}; expected (H, W, 3) RGB or (H, W) grey")


def patch_offsets(r: int, step: int = 1) -> np.ndarray:
    """Offsets ``(M, 2)`` (x, y) of an ``r x r`` square patch, raster order (rows of y, x fastest).

    Sample positions run from ``-(r-1)/2`` to ``(r-1)/2`` in steps of ``step``
    (the last one is dropped when ``step`` does not divide ``r - 1``).
    """
    if r < 1 or step < 1:
        raise ValueError(f"r and step must be >= 1, got r={r}, step={step}")
    u = np.arange(0.0, r, step) - (r - 1) / 2.0
    ox, oy = np.meshgrid(u, u)  # oy varies along rows
    return np.stack([ox.ravel(), oy.ravel()], axis=1)


def sample_patches(gray: np.ndarray, points: np.ndarray, offsets: np.ndarray, matrix: np.ndarray | None = None) -> np.ndarray:
    """Sample square patches bilinearly around ``points`` and concatenate them.

    Parameters
    ----------
    gray
        ``(H, W)`` float32 image.
    points
        ``(P, 2)`` pixel ``(x, y)`` (0-based pixel centres).
    offsets
        ``(M, 2)`` patch offsets (:func:`patch_offsets`).
    matrix
        Optional ``(2, 2)`` linear map applied to the offsets (the pose's
        ``scale * R(theta)``).

    Returns
    -------
    numpy.ndarray
        ``(P * M,)`` float64: patch of point 0 raster-scanned, then point 1, ...
    """
    off = offsets if matrix is None else offsets @ np.asarray(matrix).T
    pts = np.asarray(points, dtype=np.float64)
    mx = (pts[:, 0:1] + off[None, :, 0]).astype(np.float32)
    my = (pts[:, 1:2] + off[None, :, 1]).astype(np.float32)
    out = cv2.remap(gray, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1).astype(np.float64)


def profile_error(p_im: np.ndarray, mean: np.ndarray, components: np.ndarray) -> float:
    """Error ``E`` of eq. 4.16 for a sampled profile vector.

    ``E = (p - p_bar)^T (p - p_bar) - b^T b`` with ``b = P_p^T (p - p_bar)``
    (4.17), ``P_p`` having the orthonormal ``components`` ``(t, D)`` as columns.
    """
    d = np.asarray(p_im, dtype=np.float64) - mean
    b = components @ d
    return float(d @ d - b @ b)


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _as_landmarks(arr: np.ndarray, *, what: str, n_frames: int | None = None) -> np.ndarray:
    """Check landmarks: ``(68, 2)``, or ``(N, 68, 2)`` with ``n_frames=-1`` (any N)."""
    a = np.asarray(arr, dtype=np.float64)
    if n_frames is None:
        ok, want = a.shape == (N_POINTS, 2), f"({N_POINTS}, 2)"
    else:
        ok = a.ndim == 3 and a.shape[1:] == (N_POINTS, 2) and (n_frames < 0 or a.shape[0] == n_frames)
        want = f"({'N' if n_frames < 0 else n_frames}, {N_POINTS}, 2)"
    if not ok:
        raise LandmarkError(f"{what} has shape {a.shape}; expected {want} pixel (x, y) landmarks")
    if not np.all(np.isfinite(a)):
        raise LandmarkError(f"{what} contains NaN or infinite coordinates; give complete landmarks")
    return a


# ----------------------------------------------------------------------------- per-region model


class _RegionModel:
    """PDM + global profile model + k-means starts of one region (internal)."""

    def __init__(self, region: Region, pdm: PointDistributionModel, profile: PCAModel, starts: np.ndarray, offsets: np.ndarray) -> None:
        self.region = region
        self.pdm = pdm
        self.profile = profile
        starts = np.asarray(starts, dtype=np.float64)
        n_starts = starts.shape[0] if starts.ndim == 2 else 0
        self.starts = starts.reshape(n_starts, pdm.n_components)  # (k, nb), in s.d.
        self.offsets = offsets
        self.idx = np.asarray(region.indices)
        P = len(region.indices)
        self.shape_mean = pdm.pca_.mean_.reshape(P, 2)
        self.shape_sd = np.sqrt(np.maximum(pdm.pca_.eigenvalues_, 0.0))
        # (nb, P, 2) modes scaled by their s.d., so z (in s.d.) maps straight to points
        self.shape_modes = (pdm.pca_.components_ * self.shape_sd[:, None]).reshape(-1, P, 2)
        self.nb = pdm.n_components

    def z_from_shape(self, shape: np.ndarray, k_sd: float) -> np.ndarray:
        b, pose = self.pdm.encode(shape)
        zb = np.divide(b, self.shape_sd, out=np.zeros_like(b), where=self.shape_sd > 0)
        zb = np.clip(zb, -k_sd, k_sd)
        return np.concatenate([zb, [pose.tx, pose.ty, pose.theta / THETA_UNIT, (pose.scale - 1.0) / SCALE_UNIT]])

    def points(self, z: np.ndarray, k_sd: float) -> tuple[np.ndarray, np.ndarray]:
        """Image points ``(P, 2)`` and the pose's linear map for optimiser vector ``z``."""
        zb = np.clip(z[: self.nb], -k_sd, k_sd)
        shape = self.shape_mean + np.tensordot(zb, self.shape_modes, axes=1)
        s = float(np.clip(1.0 + z[self.nb + 3] * SCALE_UNIT, *_SCALE_LIMITS))
        A = s * _rot(z[self.nb + 2] * THETA_UNIT)
        return shape @ A.T + z[self.nb : self.nb + 2], A

    def error(self, gray: np.ndarray, z: np.ndarray, k_sd: float, normalize: bool) -> float:
        pts, A = self.points(z, k_sd)
        p = sample_patches(gray, pts, self.offsets, A)
        if normalize:
            p = _normalize(p)
        return profile_error(p, self.profile.mean_, self.profile.components_)


def _normalize(p: np.ndarray) -> np.ndarray:
    sd = p.std()
    return (p - p.mean()) / (sd if sd > 1e-8 else 1.0)


# ----------------------------------------------------------------------------- tracker


class DSMTracker:
    """Modified downhill-simplex landmark tracker (thesis Sec. 4.3.2).

    Parameters
    ----------
    regions
        The separately tracked regions; default
        :func:`~hierface.landmarks.regions.default_regions` (Table 4.1, M2).
        Every one of the 68 points must belong to some region.
    r, k
        Override patch size / number of k-means starts: one int for all
        regions or ``{region name: value}``.
    patch_step
        Sampling step inside each ``r x r`` patch (1 = every pixel, as in the
        thesis; 2 samples a quarter of the pixels: about 2x faster overall on
        GRID with the same agreement with dlib, see benchmarks/bench_dsm.py).
    shape_energy, profile_energy
        Variance fraction kept by the PDMs and the profile models (eq. 4.5).
    k_sd
        Shape parameters are clamped to ``+-k_sd`` standard deviations.
    max_iter
        Nelder-Mead iteration cap per start.
    fit_scale
        Optimise the pose scale ``sigma`` (thesis: yes). If False it stays at
        the start's value.
    normalize
        Standardise each sampled profile vector to zero mean, unit variance
        before the profile model (not in the thesis; helps under lighting change).
    combine
        How points shared by several regions are merged: ``"mean"`` or
        ``"precedence"`` (region order).
    seed
        Seed of the k-means selection of starting shapes.

    Attributes
    ----------
    regions_ : tuple of Region
        The regions actually used (after ``r``/``k`` overrides).
    models_ : dict
        Per-region fitted models (internal objects).
    n_train_ : int
        Number of frames the models were trained on.
    """

    def __init__(
        self,
        *,
        regions: Sequence[Region] | None = None,
        r: int | Mapping[str, int] | None = None,
        k: int | Mapping[str, int] | None = None,
        patch_step: int = 1,
        shape_energy: float = 0.98,
        profile_energy: float = 0.98,
        k_sd: float = 3.0,
        max_iter: int = 300,
        fit_scale: bool = True,
        normalize: bool = False,
        combine: Literal["mean", "precedence"] = "mean",
        seed: int = 0,
    ) -> None:
        self.regions = regions
        self.r = r
        self.k = k
        self.patch_step = patch_step
        self.shape_energy = shape_energy
        self.profile_energy = profile_energy
        self.k_sd = k_sd
        self.max_iter = max_iter
        self.fit_scale = fit_scale
        self.normalize = normalize
        self.combine = combine
        self.seed = seed

    # ------------------------------------------------------------------ config

    def _resolved_regions(self) -> tuple[Region, ...]:
        regs = tuple(self.regions) if self.regions is not None else default_regions()
        regs = with_params(regs, r=self.r, k=self.k)
        check_regions(regs)
        return regs

    def _config(self) -> dict[str, Any]:
        return {
            "patch_step": int(self.patch_step),
            "shape_energy": float(self.shape_energy),
            "profile_energy": float(self.profile_energy),
            "k_sd": float(self.k_sd),
            "max_iter": int(self.max_iter),
            "fit_scale": bool(self.fit_scale),
            "normalize": bool(self.normalize),
            "combine": str(self.combine),
            "seed": int(self.seed),
        }

    def _check_fitted(self) -> None:
        if not hasattr(self, "models_"):
            raise LandmarkError("the DSM tracker is not trained yet; call fit() or bootstrap() (or load a saved tracker)")

    # ------------------------------------------------------------------ training

    def fit(self, images: Sequence[np.ndarray], landmarks: np.ndarray) -> "DSMTracker":
        """Build each region's PDM, global profile model and k-means starts.

        Parameters
        ----------
        images
            Labelled frames, ``(H, W, 3)`` uint8 RGB or ``(H, W)`` grey.
        landmarks
            ``(N, 68, 2)`` pixel landmarks of those frames (N >= 2).

        Returns
        -------
        DSMTracker
            self
        """
        if self.patch_step < 1 or int(self.patch_step) != self.patch_step:
            raise ValueError(f"patch_step must be a positive integer, got {self.patch_step!r}")
        if self.combine not in ("mean", "precedence"):
            raise ValueError(f"combine must be 'mean' or 'precedence', got {self.combine!r}")
        regions = self._resolved_regions()
        lms = _as_landmarks(landmarks, what="training landmarks", n_frames=-1)
        n = lms.shape[0]
        if len(images) != n:
            raise LandmarkError(f"got {len(images)} training images but {n} landmark sets; give one per image")
        if n < 2:
            raise LandmarkError(f"the DSM tracker needs at least 2 labelled frames to learn shape variation, got {n}")
        grays = [to_gray(im) for im in images]
        models: dict[str, _RegionModel] = {}
        for reg in regions:
            models[reg.name] = self._fit_region(reg, grays, lms[:, list(reg.indices)])
        self.regions_ = regions
        self.models_ = models
        self.n_train_ = n
        return self

    def _fit_region(self, reg: Region, grays: list[np.ndarray], shapes: np.ndarray) -> _RegionModel:
        from sklearn.cluster import KMeans

        pdm = PointDistributionModel(scale=reg.scale, energy=self.shape_energy).fit(shapes)
        offsets = patch_offsets(reg.r, int(self.patch_step))
        profiles = np.empty((len(grays), len(reg.indices) * offsets.shape[0]))
        for i, (g, sh) in enumerate(zip(grays, shapes)):
            pose = pdm.pose_of(sh)
            p = sample_patches(g, sh, offsets, pose.matrix)
            profiles[i] = _normalize(p) if self.normalize else p
        profile = PCAModel.fit(profiles, energy=self.profile_energy)
        # k-means starting shapes among the training shape parameters (in s.d.)
        b, _ = pdm.encode_many(shapes)
        sd = np.sqrt(np.maximum(pdm.pca_.eigenvalues_, 0.0))
        zb = np.divide(b, sd, out=np.zeros_like(b), where=sd > 0)
        n_unique = len(np.unique(np.round(zb, 9), axis=0)) if zb.shape[1] else 1
        k = min(reg.k, n_unique) if zb.shape[1] else 0
        if k > 0:
            km = KMeans(n_clusters=k, n_init=10, random_state=self.seed).fit(zb)
            d = ((zb[:, None, :] - km.cluster_centers_[None]) ** 2).sum(-1)
            starts = zb[np.argmin(d, axis=0)]
        else:
            starts = np.zeros((0, zb.shape[1]))
        log.debug(
            "region %s: %d shape modes, %d profile modes (D=%d), %d starts",
            reg.name, pdm.n_components, profile.n_components, profiles.shape[1], len(starts),
        )
        return _RegionModel(reg, pdm, profile, starts, offsets)

    # ------------------------------------------------------------------ tracking

    def _search(self, rm: _RegionModel, gray: np.ndarray, z0: np.ndarray) -> tuple[np.ndarray, float]:
        nb = rm.nb
        steps = np.concatenate(
            [np.full(nb, SIMPLEX_STEPS["shape"]), [SIMPLEX_STEPS["tx"], SIMPLEX_STEPS["ty"], SIMPLEX_STEPS["theta"]]]
            + ([[SIMPLEX_STEPS["scale"]]] if self.fit_scale else [])
        )
        n_free = steps.size
        fixed_scale = z0[nb + 3]

        def full(x: np.ndarray) -> np.ndarray:
            return x if self.fit_scale else np.append(x, fixed_scale)

        def fun(x: np.ndarray) -> float:
            return rm.error(gray, full(x), self.k_sd, self.normalize)

        x0 = z0[:n_free].copy()
        e0 = fun(x0)
        simplex = np.vstack([x0, x0 + np.diag(steps)])
        res = minimize(
            fun,
            x0,
            method="Nelder-Mead",
            options={
                "initial_simplex": simplex,
                "maxiter": int(self.max_iter),
                "maxfev": 2 * int(self.max_iter),
                "xatol": _XATOL,
                "fatol": _FATOL_REL * max(abs(e0), 1e-12),
            },
        )
        x, e = (res.x, float(res.fun)) if res.fun <= e0 else (x0, e0)
        z = full(np.asarray(x, dtype=np.float64)).copy()
        z[:nb] = np.clip(z[:nb], -self.k_sd, self.k_sd)
        z[nb + 3] = (np.clip(1.0 + z[nb + 3] * SCALE_UNIT, *_SCALE_LIMITS) - 1.0) / SCALE_UNIT
        return z, e

    def track_region(
        self,
        name: str,
        image: np.ndarray,
        *,
        previous: np.ndarray,
        hint: np.ndarray | None = None,
        multi_start: bool = True,
    ) -> tuple[np.ndarray, float]:
        """Track one region in one frame (Sec. 4.3.2 steps 1-6).

        Parameters
        ----------
        name
            Region name.
        image
            The frame (RGB uint8, or grey; a grey float32 image is used as is).
        previous
            ``(P, 2)`` the region's landmarks in the previous frame (the first start).
        hint
            Optional ``(P, 2)`` extra starting landmarks (e.g. a detector's).
        multi_start
            If False only the ``previous`` (and ``hint``) starts are used --
            the original single-start DSM of Sec. 4.3.1.

        Returns
        -------
        points : (P, 2) float64
        error : float, the winning ``E``.
        """
        self._check_fitted()
        if name not in self.models_:
            raise LandmarkError(f"unknown region {name!r}; regions are {list(self.models_)}")
        rm = self.models_[name]
        gray = image if (image.ndim == 2 and image.dtype == np.float32) else to_gray(image)
        z_prev = rm.z_from_shape(np.asarray(previous, dtype=np.float64), self.k_sd)
        starts = [z_prev]
        if multi_start:
            for zb in rm.starts:
                z = z_prev.copy()
                z[: rm.nb] = zb
                starts.append(z)
        if hint is not None:
            starts.append(rm.z_from_shape(np.asarray(hint, dtype=np.float64), self.k_sd))
        best_z, best_e = starts[0], math.inf
        for z0 in starts:
            z, e = self._search(rm, gray, z0)
            if e < best_e:
                best_z, best_e = z, e
        pts, _ = rm.points(best_z, self.k_sd)
        return pts, best_e

    def track_frame(
        self,
        image: np.ndarray,
        *,
        previous: np.ndarray,
        hint: np.ndarray | None = None,
        multi_start: bool = True,
    ) -> tuple[np.ndarray, dict[str, float]]:
        """Track every region in one frame and merge them.

        Parameters
        ----------
        image
            ``(H, W, 3)`` uint8 RGB (or grey).
        previous
            ``(68, 2)`` landmarks of the previous frame (or any estimate to start from).
        hint
            Optional ``(68, 2)`` extra start, e.g. a detector's landmarks for this frame.
        multi_start
            Use the k-means starts (default True; False = single-start DSM).

        Returns
        -------
        landmarks : (68, 2) float32
        errors : dict, region name -> winning ``E`` (eq. 4.16).
        """
        self._check_fitted()
        prev = _as_landmarks(previous, what="previous landmarks")
        hnt = None if hint is None else _as_landmarks(hint, what="hint landmarks")
        gray = to_gray(image)
        estimates: dict[str, np.ndarray] = {}
        errors: dict[str, float] = {}
        for reg in self.regions_:
            idx = list(reg.indices)
            pts, e = self.track_region(
                reg.name, gray, previous=prev[idx], hint=None if hnt is None else hnt[idx], multi_start=multi_start
            )
            estimates[reg.name] = pts
            errors[reg.name] = e
        out = combine_regions(estimates, self.regions_, mode=self.combine)
        return out.astype(np.float32), errors

    def track(
        self,
        images: Iterable[np.ndarray],
        *,
        init: np.ndarray,
        hints: Iterable[np.ndarray | None] | None = None,
        multi_start: bool = True,
        progress: bool = False,
    ) -> Iterator[tuple[np.ndarray, dict[str, float]]]:
        """Track a sequence, each frame starting from the previous frame's solution.

        Parameters
        ----------
        images
            Frames in temporal order (any iterable; consumed lazily).
        init
            ``(68, 2)`` starting estimate for the first frame.
        hints
            Optional per-frame extra starts (``(F, 68, 2)`` array or an
            iterable of ``(68, 2)``/``None``), aligned with ``images``.
        multi_start
            Use the k-means starts.
        progress
            Show progress (a bar on a terminal, a line every half minute in a log).

        Yields
        ------
        (landmarks (68, 2) float32, errors dict) per frame.
        """
        self._check_fitted()
        prev = _as_landmarks(init, what="init landmarks")
        hint_iter = iter(hints) if hints is not None else None
        it: Iterable[np.ndarray] = images
        if progress:
            from hierface.progress import progress_bar

            it = progress_bar(images, desc="DSM tracking", unit="frame")
        for i, img in enumerate(it):
            hint = None
            if hint_iter is not None:
                try:
                    hint = next(hint_iter)
                except StopIteration:
                    raise LandmarkError(f"hints ran out at frame {i}; give one hint (or None) per frame") from None
            lm, err = self.track_frame(img, previous=prev, hint=hint, multi_start=multi_start)
            yield lm, err
            prev = lm

    # ------------------------------------------------------------------ bootstrapping

    def bootstrap(
        self,
        images: Sequence[np.ndarray],
        seed_landmarks: Mapping[int, np.ndarray],
        *,
        batch_size: int = 50,
        growth: float = 1.5,
        max_batch: int | None = None,
        max_train: int | None = 300,
        progress: bool | Callable[[int, int], None] = False,
    ) -> np.ndarray:
        """Landmark a whole sequence from a few labelled frames (Sec. 4.3.2 bootstrapping).

        The loop of the thesis without the manual check: (1) start from the
        labelled ``seed_landmarks``; (2) build the PDMs, profile models and
        k-means starts on all frames labelled so far; (3) track a batch of
        ``batch_size`` unlabelled frames; (5) add them to the labelled set,
        rebuild, grow the batch by ``growth``; (6) repeat until every frame is
        labelled. Each batch takes the unlabelled frames nearest in time to a
        labelled frame (ties: earlier frame first) and tracks each from its
        nearest labelled neighbour, so tracking spreads forwards and backwards
        from every seed. The tracker is left fitted on the final set.

        Parameters
        ----------
        images
            All frames (random access), RGB uint8 or grey.
        seed_landmarks
            ``{frame index: (68, 2)}`` hand-labelled frames (at least 2).
        batch_size
            Frames tracked before the first rebuild (thesis: 50-100).
        growth
            Factor by which the batch grows after each rebuild (>= 1).
        max_batch
            Upper limit of the batch size (None: no limit).
        max_train
            Train on at most this many labelled frames (evenly spread in time,
            always including every seed), bounding memory and fit time.
        progress
            True for progress on stderr (a bar on a terminal, a line every 30 s in a log), or a callable
            ``progress(done, total)``.

        Returns
        -------
        numpy.ndarray
            ``(F, 68, 2)`` float32 landmarks for every frame (seeds unchanged).
        """
        n_frames = len(images)
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if growth < 1:
            raise ValueError(f"growth must be >= 1, got {growth}")
        if len(seed_landmarks) < 2:
            raise LandmarkError(
                f"bootstrapping needs at least 2 labelled seed frames, got {len(seed_landmarks)}; label more frames"
            )
        out = np.full((n_frames, N_POINTS, 2), np.nan, dtype=np.float64)
        labelled = np.zeros(n_frames, dtype=bool)
        seeds = sorted(int(f) for f in seed_landmarks)
        for f in seeds:
            if not 0 <= f < n_frames:
                raise LandmarkError(f"seed frame {f} is outside the sequence (0..{n_frames - 1})")
            out[f] = _as_landmarks(seed_landmarks[f], what=f"seed landmarks of frame {f}")
            labelled[f] = True
        bar = None
        if progress is True:
            from hierface.progress import progress_bar

            bar = progress_bar(total=n_frames, initial=int(labelled.sum()), desc="DSM bootstrap", unit="frame")
        size = float(batch_size)
        round_no = 0
        while not labelled.all():
            train = self._training_subset(labelled, seeds, max_train)
            self.fit([images[i] for i in train], out[train])
            batch = self._next_batch(labelled, int(size))
            round_no += 1
            log.info("bootstrap round %d: trained on %d frames, tracking %d", round_no, len(train), len(batch))
            for f in batch:
                nb = self._nearest_labelled(labelled, f)
                lm, _ = self.track_frame(images[f], previous=out[nb])
                out[f] = lm
                labelled[f] = True
                if bar is not None:
                    bar.update(1)
                elif callable(progress):
                    progress(int(labelled.sum()), n_frames)
            size = size * growth
            if max_batch is not None:
                size = min(size, float(max_batch))
        if bar is not None:
            bar.close()
        train = self._training_subset(labelled, seeds, max_train)
        self.fit([images[i] for i in train], out[train])
        return out.astype(np.float32)

    @staticmethod
    def _training_subset(labelled: np.ndarray, seeds: list[int], max_train: int | None) -> np.ndarray:
        idx = np.flatnonzero(labelled)
        if max_train is None or len(idx) <= max_train:
            return idx
        keep = set(seeds)
        others = np.array([i for i in idx if i not in keep])
        n_more = max(max_train - len(keep), 0)
        if n_more and len(others):
            pick = others[np.unique(np.linspace(0, len(others) - 1, n_more).round().astype(int))]
            keep.update(int(i) for i in pick)
        return np.array(sorted(keep))

    @staticmethod
    def _distance_to_labelled(labelled: np.ndarray) -> np.ndarray:
        n = labelled.size
        dist = np.full(n, np.inf)
        last = -np.inf
        for i in range(n):
            if labelled[i]:
                last = i
            dist[i] = i - last
        last = np.inf
        for i in range(n - 1, -1, -1):
            if labelled[i]:
                last = i
            dist[i] = min(dist[i], last - i)
        return dist

    def _next_batch(self, labelled: np.ndarray, size: int) -> list[int]:
        dist = self._distance_to_labelled(labelled)
        cand = np.flatnonzero(~labelled)
        order = cand[np.lexsort((cand, dist[cand]))]
        return [int(i) for i in order[: max(size, 1)]]

    @staticmethod
    def _nearest_labelled(labelled: np.ndarray, f: int) -> int:
        n = labelled.size
        for d in range(1, n):
            if f - d >= 0 and labelled[f - d]:
                return f - d
            if f + d < n and labelled[f + d]:
                return f + d
        raise LandmarkError("no labelled frame to start from")  # unreachable with >= 1 seed

    # ------------------------------------------------------------------ saving

    def to_arrays(self) -> dict[str, np.ndarray]:
        """All learned state and settings as named arrays (for :func:`hierface.io.files.write_npz`).

        Settings and regions go in a JSON string array ``config``; each region
        ``NAME`` stores ``NAME.pdm.*``, ``NAME.profile.*`` and ``NAME.starts``.
        """
        self._check_fitted()
        cfg = self._config()
        cfg["regions"] = [
            {"name": reg.name, "indices": list(reg.indices), "r": reg.r, "k": reg.k, "scale": reg.scale}
            for reg in self.regions_
        ]
        cfg["n_train"] = int(self.n_train_)
        arrays: dict[str, np.ndarray] = {"config": np.asarray(json.dumps(cfg))}
        for reg in self.regions_:
            rm = self.models_[reg.name]
            arrays.update(rm.pdm.to_arrays(f"{reg.name}.pdm."))
            arrays.update(rm.profile.to_arrays(f"{reg.name}.profile."))
            arrays[f"{reg.name}.starts"] = rm.starts
        return arrays

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], *, source: str = "") -> "DSMTracker":
        """Rebuild a fitted tracker from :meth:`to_arrays` output.

        Raises
        ------
        ModelFileError
            Missing or inconsistent arrays.
        """
        src = source or "DSM tracker arrays"
        if "config" not in arrays:
            raise ModelFileError(f"{src}: no 'config' array; not a saved DSM tracker")
        try:
            cfg = json.loads(str(np.asarray(arrays["config"])))
            regions = tuple(
                Region(d["name"], tuple(int(i) for i in d["indices"]), int(d["r"]), int(d["k"]), bool(d["scale"]))
                for d in cfg.pop("regions")
            )
            n_train = int(cfg.pop("n_train"))
            tracker = cls(regions=regions, **cfg)
        except (ValueError, KeyError, TypeError) as exc:
            raise ModelFileError(f"{src}: bad 'config' array ({exc})") from None
        models: dict[str, _RegionModel] = {}
        for reg in regions:
            pdm = PointDistributionModel.from_arrays(arrays, f"{reg.name}.pdm.", source=src)
            profile = PCAModel.from_arrays(arrays, f"{reg.name}.profile.", source=src)
            offsets = patch_offsets(reg.r, tracker.patch_step)
            if pdm.n_points != len(reg.indices):
                raise ModelFileError(f"{src}: region {reg.name!r} PDM has {pdm.n_points} points, expected {len(reg.indices)}")
            if profile.n_features != len(reg.indices) * offsets.shape[0]:
                raise ModelFileError(
                    f"{src}: region {reg.name!r} profile model has {profile.n_features} features, "
                    f"expected {len(reg.indices) * offsets.shape[0]} for r={reg.r}, patch_step={tracker.patch_step}"
                )
            key = f"{reg.name}.starts"
            if key not in arrays:
                raise ModelFileError(f"{src}: missing array {key!r}")
            starts = np.asarray(arrays[key], dtype=np.float64)
            if starts.ndim != 2 or starts.shape[1] != pdm.n_components:
                raise ModelFileError(
                    f"{src}: array {key!r} has shape {starts.shape}, expected (*, {pdm.n_components})"
                )
            models[reg.name] = _RegionModel(reg, pdm, profile, starts, offsets)
        tracker.regions_ = regions
        tracker.models_ = models
        tracker.n_train_ = n_train
        return tracker

    def save(self, directory: str | os.PathLike) -> None:
        """Save to ``directory`` as ``manifest.json`` + ``arrays.npz`` (atomic, no pickle)."""
        directory = Path(directory)
        arrays = self.to_arrays()
        write_npz(directory / "arrays.npz", arrays)
        write_json(
            directory / "manifest.json",
            {"format": FORMAT_NAME, "version": FORMAT_VERSION, "n_train": int(self.n_train_),
             "regions": [reg.name for reg in self.regions_]},
        )

    @classmethod
    def load(cls, directory: str | os.PathLike) -> "DSMTracker":
        """Load a tracker written by :meth:`save`."""
        directory = Path(directory)
        try:
            manifest = read_json(directory / "manifest.json")
        except InputFileError as exc:
            raise ModelFileError(f"{directory}: not a saved DSM tracker ({exc})") from None
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
            raise ModelFileError(f"{directory}: manifest is not a {FORMAT_NAME} manifest")
        if manifest.get("version") != FORMAT_VERSION:
            raise ModelFileError(
                f"{directory}: DSM tracker format version {manifest.get('version')!r}, this hierface reads {FORMAT_VERSION}"
            )
        try:
            arrays = read_npz(directory / "arrays.npz")
        except InputFileError as exc:
            raise ModelFileError(str(exc)) from None
        return cls.from_arrays(arrays, source=str(directory / "arrays.npz"))
