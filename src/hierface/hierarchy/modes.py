"""Images of a node's modes of variation (thesis Sec. 4.8, Figs. 4.13-4.21; Sec. 10.1).

A grid: one row per mode, columns ``-sd``, ``0``, ``+sd`` standard deviations.

``kind``
    ``appearance``: the combined luminance appearance parameter ``c_i`` (shape
    and luminance vary together, eqs 4.19, 4.20); ``shape``: the PDM weight
    ``b_x,i`` with the mean texture; ``texture``: the grey-level weight
    ``b_g,i`` on the mean shape.
``colour``
    ``pca`` (the thesis's Sec. 4.8 method): hue and saturation PCA weights
    ``b_h,i``, ``b_s,i`` are set to the same number of standard deviations
    as the luminance mode (for ``shape`` the mean hue/saturation is used);
    ``lut``: hue and saturation of the nearest training frame in the node's
    colour look-up table (Sec. 4.7.1; what animation uses); ``grey``: luminance
    only. ``auto`` = ``lut`` for child nodes, ``pca`` for the root (which has no LUT).
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from hierface.hierarchy.model import HierarchicalModel
from hierface.io.files import atomic_path
from hierface.models.colour import yiq_to_rgb

__all__ = ["mode_grid", "write_mode_grid", "KINDS", "COLOURS", "mode_textures"]

KINDS = ("appearance", "shape", "texture")
COLOURS = ("auto", "pca", "lut", "grey")


def mode_textures(model: HierarchicalModel, node_name: str, mode: int, value_sd: float, *, kind: str = "appearance",
                  colour: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """(model-frame shape (P, 2), YIQ texture (n_pixels, 3)) of one point along one mode."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if colour not in COLOURS:
        raise ValueError(f"colour must be one of {COLOURS}, got {colour!r}")
    node = model.node_model(node_name)
    has_lut = bool(model.node_info(node_name).get("lut"))
    if colour == "auto":
        colour = "lut" if has_lut else "pca"
    if colour == "lut" and not has_lut:
        raise ValueError(f"node {node_name!r} has no colour look-up table; use colour='pca'")
    if kind == "appearance":
        _check_mode(mode, node.appearance.n_components, node_name, kind)
        c = np.zeros(node.appearance.n_components)
        c[mode] = value_sd * node.appearance.std_[mode]
        shape, lum = node.decode(c)
    elif kind == "shape":
        _check_mode(mode, node.pdm.n_components, node_name, kind)
        b = np.zeros(node.pdm.n_components)
        b[mode] = value_sd * node.pdm.pca_.std_[mode]
        shape = node.pdm.decode(b)
        lum = node.luminance.mean_
    else:
        _check_mode(mode, node.glm.n_components, node_name, kind)
        b = np.zeros(node.glm.n_components)
        b[mode] = value_sd * node.glm.pca_.std_[mode]
        shape, lum = node.mean_shape, node.glm.decode(b)
    if colour == "grey" or kind == "shape":
        h, s = (np.zeros_like(lum), np.zeros_like(lum)) if colour == "grey" else (node.hue.mean_, node.saturation.mean_)
    elif colour == "lut":
        h, s, _ = model.lut(node_name).lookup(lum)
    else:
        h = _pca_at(node.hue, mode, value_sd)
        s = _pca_at(node.saturation, mode, value_sd)
    return np.asarray(shape), np.stack([lum, h, s], axis=-1)


def _check_mode(mode: int, n: int, name: str, kind: str) -> None:
    if not 0 <= mode < n:
        raise ValueError(f"node {name!r} has {n} {kind} mode(s); mode {mode} does not exist")


def _pca_at(pca, mode: int, value_sd: float) -> np.ndarray:
    if mode >= pca.n_components:
        return pca.mean_
    b = np.zeros(mode + 1)
    b[mode] = value_sd * pca.std_[mode]
    return pca.reconstruct(b)


def mode_grid(model: HierarchicalModel, node_name: str, *, kind: str = "appearance", n_modes: int = 4,
              sd: float = 2.0, colour: str = "auto", scale: int = 3) -> np.ndarray:
    """(H, W, 3) uint8 RGB grid of the first ``n_modes`` modes at ``-sd, 0, +sd``."""
    node = model.node_model(node_name)
    limit = {"appearance": node.appearance.n_components, "shape": node.pdm.n_components,
             "texture": node.glm.n_components}[kind] if kind in KINDS else 0
    n_modes = min(int(n_modes), limit)
    if n_modes < 1:
        raise ValueError(f"node {node_name!r} has no {kind} modes")
    fh, fw = node.warp.frame_shape
    pad = int(np.ceil(0.15 * max(fh, fw))) + 2
    H, W = fh + 2 * pad, fw + 2 * pad
    bg = np.full((H, W, 3), 0.5, dtype=np.float32)
    cells = []
    for m in range(n_modes):
        row = []
        for v in (-sd, 0.0, sd):
            shape, yiq = mode_textures(model, node_name, m, v, kind=kind, colour=colour)
            rgb = yiq_to_rgb(yiq.astype(np.float32))
            target = node.to_reference(shape) + pad
            img, _ = node.warp.render(rgb, target, (H, W), background=bg)
            row.append(np.clip(img, 0.0, 1.0))
        cells.append(row)
    gap = 2
    grid = np.ones((n_modes * H + (n_modes - 1) * gap, 3 * W + 2 * gap, 3), dtype=np.float32)
    for i, row in enumerate(cells):
        for j, img in enumerate(row):
            grid[i * (H + gap):i * (H + gap) + H, j * (W + gap):j * (W + gap) + W] = img
    out = (grid * 255.0 + 0.5).astype(np.uint8)
    if scale > 1:
        out = cv2.resize(out, (out.shape[1] * scale, out.shape[0] * scale), interpolation=cv2.INTER_CUBIC)
    header = np.full((22, out.shape[1], 3), 255, dtype=np.uint8)
    cw = out.shape[1] // 3
    for j, label in enumerate((f"-{sd:g} sd", "mean", f"+{sd:g} sd")):
        cv2.putText(header, label, (j * cw + 4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([header, out])


def write_mode_grid(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write an RGB uint8 image as PNG, atomically."""
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(image[:, :, ::-1])):
            raise OSError(f"could not write {path}")
