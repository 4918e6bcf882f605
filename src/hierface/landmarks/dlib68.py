"""68-point landmarks from dlib's pretrained iBUG shape predictor.

The weights ship inside the ``face-recognition-models`` wheel (found with
:func:`importlib.util.find_spec`; importing that package would pull in the
``pkg_resources`` module that new setuptools removed). The predictor was
trained on the 300-W (iBUG) data, which carries a **non-commercial** licence.

Video is landmarked by *detect once, then track*: the frontal-face detector
runs on the first frame, whenever tracking looks lost and every
``redetect_every`` frames; in between the face box is derived from the
previous frame's landmarks through the box-to-landmark relation measured at
the last detection. The predictor is cheap (~1.5 ms a frame), the detector is
not (~10 ms), so this is several times faster than detecting every frame.
"""

from __future__ import annotations

import importlib.util
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hierface.errors import LandmarkError

log = logging.getLogger(__name__)

N_POINTS = 68
SCHEME = "ibug68"


def predictor_path(name: str = "shape_predictor_68_face_landmarks.dat") -> Path:
    """Path of a model file shipped by ``face-recognition-models``."""
    spec = importlib.util.find_spec("face_recognition_models")
    if spec is None or not spec.submodule_search_locations:
        raise LandmarkError(
            "the face-recognition-models package is not installed; run `make install` "
            "(it ships dlib's 68-point predictor)"
        )
    path = Path(list(spec.submodule_search_locations)[0]) / "models" / name
    if not path.exists():
        raise LandmarkError(f"{path}: dlib model file missing from face-recognition-models; reinstall it")
    return path


@dataclass
class FrameLandmarks:
    """Landmarks of one frame.

    Attributes
    ----------
    points : ndarray (68, 2) float32, NaN when no face was found
    confidence : float in [0, 1]
        Self-consistency of the predictor: its output barely moves when it is
        run again on the box derived from that output (1 = perfectly stable).
        0 when no face was found.
    n_faces : int
        Faces the detector saw when it ran on this frame (-1: tracked, not detected).
    detected : bool
        Whether the detector ran on this frame.
    box : ndarray (4,) float32
        Face box (left, top, right, bottom) the predictor used.
    """

    points: np.ndarray
    confidence: float
    n_faces: int
    detected: bool
    box: np.ndarray = field(default_factory=lambda: np.full(4, np.nan, np.float32))

    @property
    def has_face(self) -> bool:
        return bool(np.isfinite(self.points).all())


def _to_gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return np.ascontiguousarray(image, dtype=np.uint8)
    if image.ndim == 3 and image.shape[2] == 3:
        # ITU-R 601 luma, integer arithmetic (fast, exact enough for detection)
        img = image.astype(np.uint16)
        return ((img[..., 0] * 77 + img[..., 1] * 150 + img[..., 2] * 29) >> 8).astype(np.uint8)
    raise ValueError(f"expected an (H, W) or (H, W, 3) uint8 image, got shape {image.shape}")


def _landmark_box(points: np.ndarray) -> np.ndarray:
    lo, hi = points.min(axis=0), points.max(axis=0)
    return np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[0] - lo[0], hi[1] - lo[1]], dtype=np.float64)


class DlibLandmarker:
    """Detect-and-track 68-point landmarker for a video's frames, in order.

    Parameters
    ----------
    redetect_every : int
        Run the detector at least this often (frames); 0 means only when lost.
    upsample : int
        Detector upsampling (0 is enough for faces over ~80 px; raise for small faces).
    min_confidence : float
        A tracked frame whose confidence falls below this is re-detected.
    """

    def __init__(self, *, redetect_every: int = 25, upsample: int = 0, min_confidence: float = 0.5) -> None:
        import dlib  # imported here so that the rest of the package works without it

        self.redetect_every = redetect_every
        self.upsample = upsample
        self.min_confidence = min_confidence
        self._dlib = dlib
        self._detector = dlib.get_frontal_face_detector()
        self._predictor = dlib.shape_predictor(str(predictor_path()))
        self.reset()

    # -- state -----------------------------------------------------------
    def reset(self) -> None:
        """Forget the tracked face (call between unrelated videos)."""
        self._previous: np.ndarray | None = None
        self._box_relation: np.ndarray | None = None  # detector box vs landmark box
        self._since_detect = 0

    # -- primitives ------------------------------------------------------
    def _predict(self, gray: np.ndarray, box: np.ndarray) -> np.ndarray:
        rect = self._dlib.rectangle(int(round(box[0])), int(round(box[1])), int(round(box[2])), int(round(box[3])))
        shape = self._predictor(gray, rect)
        return np.array([(p.x, p.y) for p in shape.parts()], dtype=np.float32)

    def _box_from_points(self, points: np.ndarray) -> np.ndarray:
        cx, cy, w, h = _landmark_box(points)
        ox, oy, sx, sy = self._box_relation
        bw, bh = w * sx, h * sy
        bx, by = cx + ox * w, cy + oy * h
        return np.array([bx - bw / 2, by - bh / 2, bx + bw / 2, by + bh / 2], dtype=np.float64)

    def _confidence(self, gray: np.ndarray, points: np.ndarray) -> float:
        again = self._predict(gray, self._box_from_points(points))
        width = max(float(np.ptp(points[:, 0])), 1.0)
        drift = float(np.linalg.norm(again - points, axis=1).mean())
        return float(np.exp(-drift / (0.02 * width)))

    def detect(self, image: np.ndarray) -> FrameLandmarks:
        """Detect faces in one image and landmark the largest (no tracking state used)."""
        gray = _to_gray(image)
        rects, scores, _ = self._detector.run(gray, self.upsample, 0.0)
        if len(rects) == 0:
            return FrameLandmarks(np.full((N_POINTS, 2), np.nan, np.float32), 0.0, 0, True)
        areas = [r.width() * r.height() for r in rects]
        best = rects[int(np.argmax(areas))]
        box = np.array([best.left(), best.top(), best.right(), best.bottom()], dtype=np.float64)
        points = self._predict(gray, box)
        cx, cy, w, h = _landmark_box(points)
        bw, bh = box[2] - box[0], box[3] - box[1]
        self._box_relation = np.array(
            [((box[0] + box[2]) / 2 - cx) / w, ((box[1] + box[3]) / 2 - cy) / h, bw / w, bh / h]
        )
        return FrameLandmarks(points, self._confidence(gray, points), len(rects), True, box.astype(np.float32))

    def __call__(self, image: np.ndarray) -> FrameLandmarks:
        """Landmark the next frame of a video (frames must come in order)."""
        gray = _to_gray(image)
        if self._previous is not None and (self.redetect_every <= 0 or self._since_detect < self.redetect_every):
            box = self._box_from_points(self._previous)
            points = self._predict(gray, box)
            if self._plausible(points, self._previous, gray.shape):
                conf = self._confidence(gray, points)
                if conf >= self.min_confidence:
                    self._previous = points
                    self._since_detect += 1
                    return FrameLandmarks(points, conf, -1, False, box.astype(np.float32))
        result = self.detect(image)
        self._previous = result.points if result.has_face else None
        self._since_detect = 1
        return result

    @staticmethod
    def _plausible(points: np.ndarray, previous: np.ndarray, shape: tuple[int, int]) -> bool:
        _, _, w0, h0 = _landmark_box(previous)
        cx, cy, w, h = _landmark_box(points)
        cx0, cy0 = _landmark_box(previous)[:2]
        if not (0.8 < w / max(w0, 1e-6) < 1.25 and 0.8 < h / max(h0, 1e-6) < 1.25):
            return False
        if np.hypot(cx - cx0, cy - cy0) > 0.3 * max(w0, h0):
            return False
        height, width = shape[:2]
        return bool(points[:, 0].min() > -0.1 * w and points[:, 0].max() < width + 0.1 * w
                    and points[:, 1].min() > -0.1 * h and points[:, 1].max() < height + 0.1 * h)
