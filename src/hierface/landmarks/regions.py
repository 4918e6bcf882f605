"""Facial regions tracked separately by the DSM tracker (thesis Sec. 4.5, Table 4.1).

The thesis tracks six facial areas independently "in order to reduce the
number of search parameters being optimised during each iteration": mouth,
eyes, nose, jaw, left eye and right eye. Its own landmark scheme (9 mouth
points, 13 jaw points, ...) is not iBUG's, so the regions are mapped onto the
iBUG 68-point scheme as follows (indices are 0-based iBUG points):

=========== ======================================= ===== ============
region      iBUG points                             count Table 4.1 row
=========== ======================================= ===== ============
mouth       48-67 (outer and inner lip contours)    20    Mouth (9)
eyes        0, 16 (jaw tops, by the ears) and the   6     Eyes (4)
            eye corners 36, 39, 42, 45
nose        27-35                                    9     Nose (6)
jaw         0-16                                     17    Jaw (13)
left_eye    17-21 (brow) + 36-41 (eye)               11    Left-eye (9)
right_eye   22-26 (brow) + 42-47 (eye)               11    Right-eye (9)
=========== ======================================= ===== ============

``left_eye``/``right_eye`` are named by the side of the *image* they appear on
(iBUG 36-41 is the subject's right eye, seen on the image's left).

The thesis's "eyes" region holds the eye corners together with the landmarks
at the bottom of the ears, which are shared with the jaw ("the landmarks
positioned at the bottom of the left and right ears were used when tracking
both the jaw and the eye-corners", Fig. 4.11 text). iBUG has no ear points;
its jaw contour starts (point 0) and ends (point 16) next to the ears, so those
two are shared between ``jaw`` and ``eyes``. The eye corners are shared between
``eyes`` and the two single-eye regions.

Combining shared points
    :func:`combine_regions` forms the final 68 points. With ``mode="mean"``
    (the default) a point tracked by several regions is the average of their
    estimates -- the thesis gives no rule, and averaging treats the regions
    symmetrically and reduces the noise of each. With ``mode="precedence"``
    the first region in the tuple that contains the point wins.

Table 4.1 column
    Table 4.1 gives ``r`` (patch side, pixels) and ``k`` (number of k-means
    starts) for two corpora, M1 and M2. Both were captured at the same frame
    size (361x289) as GRID (360x288), so the frame size does not decide. The
    defaults here use **M2**: its smaller patches (21-31 px) suit GRID, whose
    face spans only roughly a third of the frame width (41-51 px squares
    would cover a whole eye plus brow or most of the lower face), and they make
    tracking several times faster (cost grows with r^2). Pass
    ``column="M1"`` to :func:`default_regions`, or override ``r``/``k`` per
    region with :func:`with_params`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

__all__ = [
    "Region",
    "TABLE_4_1",
    "default_regions",
    "with_params",
    "check_regions",
    "combine_regions",
]

N_POINTS = 68


@dataclass(frozen=True)
class Region:
    """One separately tracked facial region.

    Parameters
    ----------
    name
        Region name (unique within a region set).
    indices
        iBUG 68-point indices (0-based) of the region's landmarks.
    r
        Side of the square grey-level patch sampled around each landmark, in
        pixels (Sec. 4.3.2 step 3b). Odd values centre the patch on the landmark.
    k
        Number of k-means alternative starting shapes (Sec. 4.3.2 step 5).
    scale
        Whether the region's PDM aligns shapes w.r.t. scale (the thesis does
        not, Sec. 4.1.1).
    """

    name: str
    indices: tuple[int, ...]
    r: int
    k: int
    scale: bool = False

    def __post_init__(self) -> None:
        if len(self.indices) < 3:
            raise ValueError(f"region {self.name!r} needs at least 3 landmarks, got {len(self.indices)}")
        if len(set(self.indices)) != len(self.indices):
            raise ValueError(f"region {self.name!r} lists a landmark twice")
        if any(not 0 <= i < N_POINTS for i in self.indices):
            raise ValueError(f"region {self.name!r} has an index outside 0..{N_POINTS - 1}")
        if int(self.r) != self.r or self.r < 1:
            raise ValueError(f"region {self.name!r}: r must be a positive integer, got {self.r!r}")
        if int(self.k) != self.k or self.k < 0:
            raise ValueError(f"region {self.name!r}: k must be a non-negative integer, got {self.k!r}")


_INDICES: dict[str, tuple[int, ...]] = {
    "mouth": tuple(range(48, 68)),
    "eyes": (0, 16, 36, 39, 42, 45),
    "nose": tuple(range(27, 36)),
    "jaw": tuple(range(0, 17)),
    "left_eye": tuple(range(17, 22)) + tuple(range(36, 42)),
    "right_eye": tuple(range(22, 27)) + tuple(range(42, 48)),
}

TABLE_4_1: dict[str, dict[str, tuple[int, int]]] = {
    "M1": {"mouth": (41, 5), "eyes": (41, 2), "nose": (41, 8), "jaw": (51, 3), "left_eye": (51, 1), "right_eye": (51, 1)},
    "M2": {"mouth": (31, 4), "eyes": (21, 3), "nose": (21, 1), "jaw": (21, 3), "left_eye": (21, 1), "right_eye": (21, 1)},
}
"""Thesis Table 4.1: ``{column: {region: (r, k)}}``."""


def default_regions(column: Literal["M1", "M2"] = "M2") -> tuple[Region, ...]:
    """The six Table 4.1 regions on the iBUG scheme with ``r``, ``k`` from one column.

    Parameters
    ----------
    column
        ``"M2"`` (default, see the module docstring for why) or ``"M1"``.
    """
    if column not in TABLE_4_1:
        raise ValueError(f"column must be 'M1' or 'M2', got {column!r}")
    table = TABLE_4_1[column]
    return tuple(Region(name, _INDICES[name], *table[name]) for name in _INDICES)


def with_params(
    regions: Sequence[Region],
    *,
    r: int | Mapping[str, int] | None = None,
    k: int | Mapping[str, int] | None = None,
) -> tuple[Region, ...]:
    """Return ``regions`` with ``r`` and/or ``k`` overridden.

    Parameters
    ----------
    regions
        Region set to modify.
    r, k
        A single value for every region, or ``{region name: value}`` for some.
        Unknown region names raise ``ValueError``.
    """
    names = {reg.name for reg in regions}

    def lookup(spec: int | Mapping[str, int] | None, reg: Region, attr: str) -> int:
        if spec is None:
            return getattr(reg, attr)
        if isinstance(spec, Mapping):
            unknown = set(spec) - names
            if unknown:
                raise ValueError(f"{attr} given for unknown region(s) {sorted(unknown)}; regions are {sorted(names)}")
            return int(spec.get(reg.name, getattr(reg, attr)))
        return int(spec)

    return tuple(replace(reg, r=lookup(r, reg, "r"), k=lookup(k, reg, "k")) for reg in regions)


def check_regions(regions: Sequence[Region], *, n_points: int = N_POINTS) -> None:
    """Raise ``ValueError`` unless names are unique and every point is in some region."""
    names = [reg.name for reg in regions]
    if len(set(names)) != len(names):
        raise ValueError(f"region names must be unique, got {names}")
    covered = np.zeros(n_points, dtype=bool)
    for reg in regions:
        covered[list(reg.indices)] = True
    if not covered.all():
        missing = np.flatnonzero(~covered).tolist()
        raise ValueError(f"landmarks {missing} belong to no region; every one of the {n_points} points must be tracked")


def combine_regions(
    estimates: Mapping[str, np.ndarray],
    regions: Sequence[Region],
    *,
    mode: Literal["mean", "precedence"] = "mean",
    n_points: int = N_POINTS,
) -> np.ndarray:
    """Merge per-region landmark estimates into one ``(68, 2)`` array.

    Parameters
    ----------
    estimates
        ``{region name: (len(region.indices), 2)}`` for every region in ``regions``.
    regions
        The region set (its order is the precedence order).
    mode
        ``"mean"``: average all estimates of a shared point. ``"precedence"``:
        the first region (in ``regions`` order) containing the point wins.

    Returns
    -------
    numpy.ndarray
        ``(n_points, 2)`` float64; NaN where no region gives the point.
    """
    if mode not in ("mean", "precedence"):
        raise ValueError(f"mode must be 'mean' or 'precedence', got {mode!r}")
    total = np.zeros((n_points, 2))
    count = np.zeros(n_points)
    for reg in regions:
        pts = np.asarray(estimates[reg.name], dtype=np.float64)
        if pts.shape != (len(reg.indices), 2):
            raise ValueError(f"estimate for {reg.name!r} has shape {pts.shape}, expected ({len(reg.indices)}, 2)")
        idx = np.asarray(reg.indices)
        if mode == "precedence":
            new = count[idx] == 0
            total[idx[new]] = pts[new]
            count[idx[new]] = 1
        else:
            total[idx] += pts
            count[idx] += 1
    out = np.full((n_points, 2), np.nan)
    ok = count > 0
    out[ok] = total[ok] / count[ok, None]
    return out
