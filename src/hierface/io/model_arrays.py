"""Checks of the named arrays a model file holds (as read by :func:`hierface.io.files.read_npz`).

A model component (a speech synthesiser, a PCA, a GMM ...) saves itself as a
mapping of names to arrays, with a ``format`` and ``version`` scalar. Loading
goes through these checks, so a damaged or foreign file is refused with a
:class:`~hierface.errors.ModelFileError` naming the array, never a traceback.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from hierface.errors import ModelFileError

__all__ = ["check_model_array", "scalar", "check_format"]


def check_model_array(
    arrays: Mapping[str, np.ndarray], name: str, shape: tuple[int | None, ...], *, source: str
) -> np.ndarray:
    """Fetch ``arrays[name]`` and check its shape, raising :class:`ModelFileError`."""
    if name not in arrays:
        raise ModelFileError(f"{source or 'model arrays'}: array {name!r} is missing")
    arr = np.asarray(arrays[name])
    if arr.ndim != len(shape) or any(w is not None and g != w for g, w in zip(arr.shape, shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ModelFileError(f"{source or 'model arrays'}: array {name!r} has shape {arr.shape}, expected {want}")
    if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
        raise ModelFileError(f"{source or 'model arrays'}: array {name!r} holds non-finite values")
    return arr


def scalar(arrays: Mapping[str, np.ndarray], name: str, *, source: str) -> Any:
    """Fetch a 0-d array as a Python scalar (str, int, float, bool)."""
    arr = check_model_array(arrays, name, (), source=source)
    return arr.item()


def check_format(arrays: Mapping[str, np.ndarray], kind: str, *, version: int = 1, source: str) -> None:
    """Raise ModelFileError unless ``arrays`` hold a ``hierface.<kind>`` model of ``version``."""
    fmt = scalar(arrays, "format", source=source)
    if fmt != f"hierface.{kind}":
        raise ModelFileError(f"{source}: format {fmt!r} is not a hierface {kind}")
    if int(scalar(arrays, "version", source=source)) != version:
        raise ModelFileError(f"{source}: unsupported {kind} version; re-train the model")
