"""Mode-of-variation images."""

from __future__ import annotations

import numpy as np
import pytest

from hierface.errors import SpecError
from hierface.hierarchy.model import HierarchicalModel
from hierface.hierarchy.modes import mode_grid, mode_textures

from .test_build import _run, corpus_dir, model1_dir  # noqa: F401  (session fixtures)


def test_mode_grid_layout_and_variation(model1_dir):  # noqa: F811
    m = HierarchicalModel.load(model1_dir)
    img = mode_grid(m, "right_eye", n_modes=2, sd=2, scale=1)
    node = m.node_model("right_eye")
    assert img.dtype == np.uint8 and img.ndim == 3
    h, w = node.warp.frame_shape
    assert img.shape[1] > 3 * w and img.shape[0] > 2 * h
    # the mean column is the same for every row; the +-sd columns differ from it
    s_minus, t_minus = mode_textures(m, "right_eye", 0, -2.0)
    s0, t0 = mode_textures(m, "right_eye", 0, 0.0)
    s_plus, t_plus = mode_textures(m, "right_eye", 0, 2.0)
    np.testing.assert_allclose(s0, node.mean_shape, atol=1e-9)
    assert np.abs(t_plus[:, 0] - t_minus[:, 0]).max() > 0.02
    np.testing.assert_allclose(s_plus - s0, -(s_minus - s0), atol=1e-9)


@pytest.mark.parametrize("kind", ["appearance", "shape", "texture"])
@pytest.mark.parametrize("colour", ["pca", "lut", "grey"])
def test_every_kind_and_colour(model1_dir, kind, colour):  # noqa: F811
    m = HierarchicalModel.load(model1_dir)
    shape, yiq = mode_textures(m, "mouth", 1, 1.5, kind=kind, colour=colour)
    assert shape.shape == (m.spec.node("mouth").n_points, 2)
    assert yiq.shape == (m.node_model("mouth").n_pixels, 3) and np.isfinite(yiq).all()
    if colour == "grey":
        assert not yiq[:, 1:].any()


def test_root_has_no_lut_colour(model1_dir):  # noqa: F811
    m = HierarchicalModel.load(model1_dir)
    with pytest.raises(ValueError, match="no colour look-up table"):
        mode_textures(m, "face", 0, 1.0, colour="lut")
    mode_textures(m, "face", 0, 1.0)  # auto -> pca


def test_modes_command_writes_png(model1_dir, tmp_path, capsys):  # noqa: F811
    import cv2

    out = tmp_path / "eye.png"
    assert _run(["modes", str(model1_dir), "--node", "left_eye", "--modes", "2", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 50
    with pytest.raises(SpecError, match="no node"):
        _run(["modes", str(model1_dir), "--node", "nose", "--out", str(out)])
