"""Drawing a corpus frame with its numbered landmarks (``hierface corpus show``)."""

from __future__ import annotations

import os

import cv2
import numpy as np

from hierface.corpus.store import Corpus
from hierface.io.files import atomic_path


def draw_landmarks(frame: np.ndarray, points: np.ndarray, *, scale: int = 3, numbers: bool = True) -> np.ndarray:
    """Upscale ``frame`` by ``scale`` and draw ``points`` (numbered) on it; RGB uint8 out."""
    img = cv2.resize(frame, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
    if not np.isfinite(points).all():
        cv2.putText(img, "no face", (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (255, 0, 0), 2, cv2.LINE_AA)
        return img
    groups = [(range(0, 17), (255, 255, 0)), (range(17, 27), (255, 128, 0)), (range(27, 36), (0, 255, 255)),
              (range(36, 48), (0, 255, 0)), (range(48, 68), (255, 0, 255))]
    for idx, colour in groups:
        for i in idx:
            x, y = points[i] * scale
            cv2.circle(img, (int(round(x)), int(round(y))), 3, colour, -1, cv2.LINE_AA)
            if numbers:
                cv2.putText(img, str(i), (int(x) + 4, int(y) - 4), cv2.FONT_HERSHEY_PLAIN, 0.8, colour, 1, cv2.LINE_AA)
    return img


def show_frame(corpus: Corpus, index: int, out_png: str | os.PathLike, *, scale: int = 3) -> None:
    """Write frame ``index`` of ``corpus`` with its landmarks to ``out_png``."""
    img = draw_landmarks(corpus.frame(index), corpus.landmarks[index], scale=scale)
    conf = float(corpus.confidence[index])
    cv2.putText(img, f"frame {index}  confidence {conf:.2f}", (10, img.shape[0] - 10),
                cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    with atomic_path(out_png, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {out_png}")
