"""One node of the hierarchy and its six models (thesis Sec. 4.7).

A :class:`NodeModel` holds, for one sub-facial region:

* the shape model (PDM, eq. 4.18) on the node's points
  (:meth:`hierface.hierarchy.spec.NodeSpec.points`), Procrustes-aligned for
  translation + rotation (+ scale when the node's ``scale_alignment`` is set);
* its *reference frame*: the PDM mean shape translated into a pixel frame
  with a small margin (:class:`~hierface.models.warp.PiecewiseAffineWarp`), so
  a shape-free texture has the resolution of the video;
* the grey-level model of photometrically normalised luminance (Sec. 4.1.2)
  and the combined luminance appearance model ``W = r I`` (eqs 4.19, 4.20);
* plain PCA models of unnormalised luminance ``l`` (4.21), hue ``h`` (the YIQ
  I channel, 4.22) and saturation ``s`` (the Q channel, 4.23).

Textures are YIQ of float RGB in [0, 1] (so Y is in [0, 1]); multiply by 255
for grey levels. Shapes are in pixels. Three coordinate frames matter:

``image``
    the video frame; ``image = pose.apply(model)``.
``model``
    the PDM frame: the aligned shape, centred at the origin (``decode`` returns
    shapes in this frame).
``reference``
    the node's shape-free pixel frame: ``reference = model + ref_offset``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from hierface.errors import ModelFileError
from hierface.hierarchy.spec import NodeSpec
from hierface.models.appearance import AppearanceModel
from hierface.models.colour import RGB_TO_YIQ
from hierface.models.pca import PCAModel, require_array
from hierface.models.pdm import PointDistributionModel, Pose
from hierface.models.texture import GreyLevelModel, denormalise_texture
from hierface.models.warp import PiecewiseAffineWarp

__all__ = ["NodeModel", "TextureSampler", "frame_to_float", "PARAM_KINDS"]

#: per-frame parameter arrays stored for every node (see :meth:`NodeModel.encode_batch`).
PARAM_KINDS = ("c", "b_x", "b_g", "b_l", "b_h", "b_s", "pose", "alpha", "beta")

#: margin (pixels) around the mean shape in a node's reference frame.
DEFAULT_MARGIN = 3


#: uint8 -> [0, 1] float32 scale of :func:`frame_to_float` (and of :meth:`TextureSampler.sample` on uint8 frames)
_U8_SCALE = np.float32(1.0 / 255.0)


def frame_to_float(frame: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> float32 RGB in [0, 1] (float input is returned as float32)."""
    f = np.asarray(frame)
    if f.ndim != 3 or f.shape[2] != 3:
        raise ValueError(f"a frame must be (H, W, 3) RGB, got shape {f.shape}")
    if f.dtype == np.uint8:
        return f.astype(np.float32) * _U8_SCALE
    return f.astype(np.float32, copy=False)


class TextureSampler:
    """Fast shape-free YIQ sampling for one warp.

    Same result as ``warp.sample(rgb_to_yiq(frame), shape)`` (bilinear,
    border-clamped), but the bilinear gather runs in float32 on the RGB frame and only the sampled
    pixels are converted to YIQ (the conversion is linear, so the order does not matter). Every
    gather is a :func:`numpy.take` (source coordinates from each pixel's three vertices, the
    four neighbours' rows of the frame), faster than fancy indexing. A uint8 frame is sampled
    without converting it whole: only the gathered values are scaled as :func:`frame_to_float`
    scales them, so ``sample(frame, s) == sample(frame_to_float(frame), s)`` exactly.
    """

    def __init__(self, warp: PiecewiseAffineWarp) -> None:
        self.warp = warp
        self._bary = warp.pixel_bary.astype(np.float64)
        self._verts = np.ascontiguousarray(warp.triangles[warp.pixel_triangle], dtype=np.intp)
        self._yiq = RGB_TO_YIQ.T.astype(np.float32)

    def source_points(self, shape: np.ndarray) -> np.ndarray:
        """(n_pixels, 2) image (x, y) that each texture element samples, for image shape ``shape``."""
        pts = np.asarray(shape, dtype=np.float64)
        if pts.shape != (self.warp.n_points, 2):
            raise ValueError(f"shape must be ({self.warp.n_points}, 2), got {pts.shape}")
        return np.stack([np.einsum("nk,nk->n", self._bary, np.take(pts[:, j], self._verts)) for j in (0, 1)],
                        axis=1)

    def sample(self, frame: np.ndarray, shape: np.ndarray) -> np.ndarray:
        """(n_pixels, 3) float32 YIQ texture of an RGB frame (uint8, or float32 in [0, 1]) under ``shape``."""
        src = self.source_points(shape)
        h, w = frame.shape[:2]
        x = np.clip(src[:, 0], 0.0, w - 1.0)
        y = np.clip(src[:, 1], 0.0, h - 1.0)
        x0 = np.minimum(x.astype(np.intp), max(w - 2, 0))
        y0 = np.minimum(y.astype(np.intp), max(h - 2, 0))
        fx = (x - x0).astype(np.float32)[:, None]
        fy = (y - y0).astype(np.float32)[:, None]
        flat = frame.reshape(-1, 3)
        if flat.dtype == np.uint8:
            gather = lambda i: np.take(flat, i, axis=0).astype(np.float32) * _U8_SCALE  # noqa: E731
        else:
            flat = flat.astype(np.float32, copy=False)
            gather = lambda i: np.take(flat, i, axis=0)  # noqa: E731
        i00 = y0 * w + x0
        top = gather(i00) * (1 - fx) + gather(i00 + 1) * fx
        bot = gather(i00 + w) * (1 - fx) + gather(i00 + w + 1) * fx
        rgb = top * (1 - fy) + bot * fy
        return rgb @ self._yiq


@dataclass
class NodeModel:
    """The six models of one node plus its reference frame.

    Attributes
    ----------
    spec : NodeSpec
    pdm : PointDistributionModel (shape model, eq. 4.18)
    warp : PiecewiseAffineWarp on the mean shape in the reference frame
    glm : GreyLevelModel of photometrically normalised luminance
    appearance : AppearanceModel (luminance appearance, eqs 4.19, 4.20)
    luminance, hue, saturation : PCAModel of raw Y, I and Q shape-free vectors
    """

    spec: NodeSpec
    pdm: PointDistributionModel
    warp: PiecewiseAffineWarp
    glm: GreyLevelModel
    appearance: AppearanceModel
    luminance: PCAModel
    hue: PCAModel
    saturation: PCAModel

    def __post_init__(self) -> None:
        self._sampler: TextureSampler | None = None

    # ------------------------------------------------------------------ geometry

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def n_pixels(self) -> int:
        return self.warp.n_pixels

    @property
    def mean_shape(self) -> np.ndarray:
        """(P, 2) PDM mean shape in the model frame (centred at the origin)."""
        return self.pdm.mean_shape_

    @property
    def ref_offset(self) -> np.ndarray:
        """(2,) translation from the model frame to the reference frame."""
        return self.warp.reference[0] - self.pdm.mean_shape_[0]

    def to_reference(self, model_points: np.ndarray) -> np.ndarray:
        """Model-frame points -> reference-frame points."""
        return np.asarray(model_points, dtype=np.float64) + self.ref_offset

    @property
    def sampler(self) -> TextureSampler:
        if self._sampler is None:
            self._sampler = TextureSampler(self.warp)
        return self._sampler

    def points(self, landmarks: np.ndarray) -> np.ndarray:
        """The node's image points from (…, 68, 2) landmarks."""
        return self.spec.points(np.asarray(landmarks, dtype=np.float64))

    # ------------------------------------------------------------------ sampling / encoding

    def sample(self, frame: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
        """(n_pixels, 3) float32 shape-free YIQ texture of ``frame`` (uint8 or float RGB) under ``landmarks`` (68, 2)."""
        return self.sampler.sample(frame_to_float(frame), self.points(landmarks))

    def encode_batch(self, points: np.ndarray, yiq: np.ndarray) -> dict[str, np.ndarray]:
        """Encode N frames' node points (N, P, 2) and YIQ textures (N, n_pixels, 3).

        Returns arrays keyed by :data:`PARAM_KINDS`: ``c`` (N, t), ``b_x``
        (N, kx), ``b_g`` (N, kg), ``b_l``/``b_h``/``b_s`` (N, k), ``pose``
        (N, 4) as (tx, ty, theta, scale), ``alpha``/``beta`` (N,).
        """
        b_x, pose = self.pdm.encode_many(np.asarray(points, dtype=np.float64))
        Y = np.asarray(yiq[..., 0], dtype=np.float64)
        b_g, alpha, beta = self.glm.encode(Y)
        return {
            "c": self.appearance.encode(b_x, b_g),
            "b_x": b_x,
            "b_g": b_g,
            "b_l": self.luminance.project(Y),
            "b_h": self.hue.project(np.asarray(yiq[..., 1], dtype=np.float64)),
            "b_s": self.saturation.project(np.asarray(yiq[..., 2], dtype=np.float64)),
            "pose": pose,
            "alpha": np.asarray(alpha, dtype=np.float64),
            "beta": np.asarray(beta, dtype=np.float64),
        }

    def encode(self, frame: np.ndarray, landmarks: np.ndarray) -> dict[str, np.ndarray]:
        """Parameters of one frame (uint8 RGB) with its (68, 2) landmarks; arrays as in :meth:`encode_batch` without the N axis."""
        pts = self.points(landmarks)
        tex = self.sampler.sample(frame_to_float(frame), pts)
        out = self.encode_batch(pts[None], tex[None])
        return {k: v[0] for k, v in out.items()}

    # ------------------------------------------------------------------ decoding

    def decode(
        self, c: np.ndarray, *, alpha: float | None = None, beta: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Appearance parameters -> (shape (P, 2) in the model frame, luminance texture (n_pixels,)).

        The luminance is denormalised with ``alpha``/``beta`` (default: the
        training means), i.e. it is in the Y units of the training data ([0, 1]).
        """
        c = np.asarray(c, dtype=np.float64)
        shape = self.appearance.decode_shape(c).reshape(-1, 2)
        g = self.appearance.decode_texture(c)
        a = self.glm.default_alpha if alpha is None else alpha
        b = self.glm.default_beta if beta is None else beta
        return shape, denormalise_texture(g, a, b)

    def decode_image(self, c: np.ndarray, pose: np.ndarray | Pose, *, alpha: float | None = None,
                     beta: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(image-frame shape (P, 2), luminance (n_pixels,)) for parameters ``c`` and a pose (tx, ty, theta, scale)."""
        shape, lum = self.decode(c, alpha=alpha, beta=beta)
        p = pose if isinstance(pose, Pose) else Pose.from_array(pose)
        return p.apply(shape), lum

    def colour(self, b_l: np.ndarray | None = None, b_h: np.ndarray | None = None,
               b_s: np.ndarray | None = None) -> np.ndarray:
        """(n_pixels, 3) YIQ texture from the luminance/hue/saturation PCA weights (missing ones: the mean)."""
        parts = []
        for pca, b in ((self.luminance, b_l), (self.hue, b_h), (self.saturation, b_s)):
            parts.append(pca.mean_ if b is None else pca.reconstruct(b))
        return np.stack(parts, axis=-1)

    # ------------------------------------------------------------------ sizes / files

    def sizes(self) -> dict[str, int]:
        """Component counts of the six models and the texture length."""
        return {
            "n_points": int(self.pdm.n_points), "n_pixels": int(self.n_pixels),
            "frame_shape": list(self.warp.frame_shape),
            "shape": self.pdm.n_components, "grey_level": self.glm.n_components,
            "appearance": self.appearance.n_components, "luminance": self.luminance.n_components,
            "hue": self.hue.n_components, "saturation": self.saturation.n_components,
        }

    def to_arrays(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        out.update(self.pdm.to_arrays("pdm."))
        out.update(self.warp.to_arrays("warp."))
        out.update(self.glm.to_arrays("glm."))
        out.update(self.appearance.to_arrays("app.", include_submodels=False))
        out.update(self.luminance.to_arrays("lum."))
        out.update(self.hue.to_arrays("hue."))
        out.update(self.saturation.to_arrays("sat."))
        return out

    @classmethod
    def from_arrays(cls, spec: NodeSpec, arrays: Mapping[str, np.ndarray], *, source: str) -> "NodeModel":
        """Rebuild a node from :meth:`to_arrays` output; every shape is checked (:class:`ModelFileError`)."""
        pdm = PointDistributionModel.from_arrays(arrays, "pdm.", source=source)
        if pdm.n_points != spec.n_points:
            raise ModelFileError(
                f"{source}: array 'pdm.pca.mean' holds {pdm.n_points} points but node {spec.name!r} of the "
                f"spec has {spec.n_points}; the model was built from another hierarchy - retrain it"
            )
        warp_ref = require_array(arrays, "warp.reference", (pdm.n_points, 2), source=source)
        del warp_ref
        warp = PiecewiseAffineWarp.from_arrays(arrays, "warp.", source=source)
        glm = GreyLevelModel.from_arrays(arrays, "glm.", source=source)
        n = warp.n_pixels
        if glm.pca_.n_features != n:
            raise ModelFileError(
                f"{source}: array 'glm.pca.mean' has shape ({glm.pca_.n_features},), expected ({n},) "
                "(the node's pixel count)"
            )
        app = AppearanceModel.from_arrays(arrays, "app.", source=source, shape_pca=pdm.pca_, texture_pca=glm.pca_)
        pcas = []
        for prefix in ("lum.", "hue.", "sat."):
            mean = require_array(arrays, prefix + "mean", (n,), source=source)
            del mean
            pcas.append(PCAModel.from_arrays(arrays, prefix, source=source))
        return cls(spec, pdm, warp, glm, app, *pcas)
