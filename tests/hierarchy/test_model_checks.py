"""The model manifest's type checks and the array range checks, on hand-made manifests and arrays."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hierface.errors import ModelFileError
from hierface.hierarchy.model import (FORMAT_NAME, FORMAT_VERSION, RANGE_CHECK_ALWAYS_BYTES, check_array_ranges,
                                      check_manifest, check_node_info)

M = Path("m/manifest.json")


def _manifest(**change) -> dict:
    m = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "spec": {}, "nodes": {}, "n_frames": 10, "n_used": 8,
         "stages": {}, "checksums": {"algorithm": "xxh3_64", "files": {"nodes/a.npz": {"x": "00"}}}}
    m.update(change)
    return m


def test_a_good_manifest_passes():
    check_manifest(_manifest(), M)
    check_manifest({k: v for k, v in _manifest().items() if k != "checksums"}, M)  # an older model


@pytest.mark.parametrize("change, words", [
    ({"n_frames": "10"}, "'n_frames' must be a whole number"),
    ({"n_frames": True}, "'n_frames' must be a whole number"),
    ({"n_used": -1}, "'n_used' must be a whole number"),
    ({"n_used": 11}, "n_used 11 is more than n_frames 10"),
    ({"nodes": []}, "'nodes' must be an object"),
    ({"spec": "model2"}, "'spec' must be an object"),
    ({"stages": [1]}, "'stages' must be an object"),
    ({"checksums": [1]}, "'checksums' is not an object"),
    ({"checksums": {"algorithm": "md5", "files": {}}}, "'checksums' is not an object"),
    ({"checksums": {"algorithm": "xxh3_64", "files": {"a": {"x": 1}}}}, "'checksums' is not an object"),
    ({"format": "other"}, "format is 'other'"),
    ({"version": 99}, "version 99 is not supported"),
])
def test_wrong_types_name_the_entry(change, words):
    with pytest.raises(ModelFileError, match=words):
        check_manifest(_manifest(**change), M)


def test_not_an_object_and_missing_entries():
    for bad in ([1, 2], "text", None, 3):
        with pytest.raises(ModelFileError, match="not a model manifest"):
            check_manifest(bad, M)
    m = _manifest()
    del m["n_used"]
    with pytest.raises(ModelFileError, match="'n_used' is missing"):
        check_manifest(m, M)


def test_node_entries():
    info = {k: 4 for k in ("n_points", "n_pixels", "shape", "grey_level", "appearance", "luminance", "hue",
                           "saturation")}
    assert check_node_info(dict(info, lut=True), "mouth", M)["lut"] is True
    with pytest.raises(ModelFileError, match="node 'mouth' of the spec has no entry"):
        check_node_info(None, "mouth", M)
    with pytest.raises(ModelFileError, match="entry of node 'mouth' must be an object"):
        check_node_info([1], "mouth", M)
    with pytest.raises(ModelFileError, match="'luminance' must be a whole number"):
        check_node_info(dict(info, luminance=4.0), "mouth", M)
    with pytest.raises(ModelFileError, match="'lut' must be true or false"):
        check_node_info(dict(info, lut="yes"), "mouth", M)


def test_range_checks_name_the_array():
    p = Path("nodes/mouth.npz")
    basis = np.linalg.qr(np.random.default_rng(0).standard_normal((6, 3)))[0].T  # orthonormal rows
    good = {"lum.components": basis, "lum.eigenvalues": np.array([3.0, 1.0, 0.0]), "lum.mean": np.full(6, 0.5),
            "warp.triangles": np.array([[0, 1, 2]]), "pdm.pca.mean": np.array([-60.0, 75.0])}
    check_array_ranges(p, good, verified=False, index_bounds={"warp.triangles": 3})
    for name, value, words in [
        ("lum.components", basis * 1e30, "'lum.components' holds values from"),
        ("lum.components", basis * 1.5, "outside its valid range"),
        ("lum.eigenvalues", np.array([3.0, -1.0, 0.0]), "'lum.eigenvalues'"),
        ("lum.mean", np.array([0.5, np.nan, 0, 0, 0, 0]), "NaN or infinite"),
        ("lum.mean", np.array([0.5, np.inf, 0, 0, 0, 0]), "NaN or infinite"),
        ("pdm.pca.mean", np.array([1e10, 0.0]), "'pdm.pca.mean'"),
    ]:
        with pytest.raises(ModelFileError, match=words):
            check_array_ranges(p, {**good, name: value}, verified=False)
    with pytest.raises(ModelFileError, match="'warp.triangles' holds indices outside 0..2"):
        check_array_ranges(p, {**good, "warp.triangles": np.array([[0, 1, 3]])}, verified=False,
                           index_bounds={"warp.triangles": 3})


def test_verified_large_arrays_are_not_scanned_again():
    big = np.zeros(RANGE_CHECK_ALWAYS_BYTES // 8 + 1)
    big[5] = np.nan
    check_array_ranges(Path("x.npz"), {"lum.mean": big}, verified=True)  # its checksum vouches for it
    with pytest.raises(ModelFileError, match="NaN"):
        check_array_ranges(Path("x.npz"), {"lum.mean": big}, verified=False)
    small = np.array([np.nan])
    with pytest.raises(ModelFileError, match="NaN"):  # small arrays are always checked
        check_array_ranges(Path("x.npz"), {"lum.mean": small}, verified=True)
