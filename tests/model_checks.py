"""Comparisons of two trained models shared by the training tests (threads, Dask, single process)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hierface.hierarchy.model import HierarchicalModel


def assert_same_model(a: Path, b: Path, *, rtol: float = 1e-6,
                      kinds: tuple[str, ...] = ("b_l", "b_g", "c", "alpha", "pose"), luts: bool = True) -> None:
    """Every node's four texture PCAs (sizes, eigenvalues, leading components), appearance model (size,
    eigenvalues), per-frame parameters ``kinds`` (to sign) and look-up tables of the models in ``a`` and
    ``b`` agree."""
    ma, mb = HierarchicalModel.load(a), HierarchicalModel.load(b)
    assert ma.manifest["nodes"].keys() == mb.manifest["nodes"].keys()
    for name in ma.node_names:
        na, nb = ma.node_model(name), mb.node_model(name)
        for pa, pb in ((na.luminance, nb.luminance), (na.hue, nb.hue), (na.saturation, nb.saturation),
                       (na.glm.pca_, nb.glm.pca_)):
            assert pa.n_components == pb.n_components
            np.testing.assert_allclose(pa.eigenvalues_, pb.eigenvalues_, rtol=rtol)
            np.testing.assert_allclose(np.abs(np.sum(pa.components_[:5] * pb.components_[:5], axis=1)), 1, atol=1e-6)
        assert na.appearance.n_components == nb.appearance.n_components
        np.testing.assert_allclose(na.appearance.eigenvalues_, nb.appearance.eigenvalues_, rtol=rtol)
        pa, pb = ma.params(name), mb.params(name)
        for kind in kinds:
            np.testing.assert_allclose(np.abs(pa[kind]), np.abs(pb[kind]), rtol=1e-4, atol=1e-5, equal_nan=True)
        assert ma.node_info(name)["streaming_peak_components"] == mb.node_info(name)["streaming_peak_components"]
        if luts and ma.node_info(name)["lut"]:
            np.testing.assert_array_equal(np.asarray(ma.lut(name).values), np.asarray(mb.lut(name).values))
