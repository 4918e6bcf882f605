"""Reconstruction and display (thesis Ch. 9).

* :mod:`hierface.render.postprocess` - unsharp masking of synthetic faces (Sec. 9.3).
* :mod:`hierface.render.background` - aligning, warping the background and
  pasting the face back into footage (Sec. 9.4).
"""

from hierface.render.background import (
    BackgroundFrame,
    BackgroundSequence,
    align_to_background,
    apply_rigid,
    blend_weights,
    insert_face,
    paste,
    warp_background,
)
from hierface.render.postprocess import unsharp_kernel, unsharp_mask

__all__ = [
    "BackgroundFrame",
    "BackgroundSequence",
    "align_to_background",
    "apply_rigid",
    "blend_weights",
    "insert_face",
    "paste",
    "unsharp_kernel",
    "unsharp_mask",
    "warp_background",
]
