"""Parameter tracks: per-observation ``(T, d)`` arrays, checked before a model sees them.

A *track* is one observation's parameters over time (an appearance track of a
node, a speech track), float64, one row per frame. Models that learn from
several observations take a list of tracks and concatenate them for
frame-level statistics.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hierface.errors import HierfaceError

__all__ = ["TrackError", "as_track_list", "paired_tracks"]


class TrackError(HierfaceError):
    """Parameter tracks handed to a model are malformed.

    (Wrong number of dimensions, mismatched lengths between appearance and
    speech, too few frames, non-finite values, a different dimension from the
    one the model was trained with ...)
    """


def as_track_list(tracks: np.ndarray | Sequence[np.ndarray], *, name: str) -> list[np.ndarray]:
    """Return ``tracks`` as a list of 2-D float64 arrays of one common width.

    A single ``(T, d)`` array is taken as one observation.
    """
    if isinstance(tracks, np.ndarray):
        tracks = [tracks]
    out: list[np.ndarray] = []
    for i, t in enumerate(tracks):
        a = np.asarray(t, dtype=np.float64)
        if a.ndim != 2:
            raise TrackError(f"{name}[{i}] has shape {a.shape}; expected a (T, d) track")
        if a.shape[0] == 0:
            raise TrackError(f"{name}[{i}] is empty; drop empty observations before training")
        if not np.all(np.isfinite(a)):
            raise TrackError(f"{name}[{i}] contains NaN or infinite values; clean the track first")
        out.append(a)
    if not out:
        raise TrackError(f"{name} holds no observations")
    widths = {a.shape[1] for a in out}
    if len(widths) != 1:
        raise TrackError(f"{name}: observations have different widths {sorted(widths)}")
    return out


def paired_tracks(
    A_list: np.ndarray | Sequence[np.ndarray], S_list: np.ndarray | Sequence[np.ndarray]
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Validate appearance/speech observation lists of matching lengths."""
    A = as_track_list(A_list, name="A_list")
    S = as_track_list(S_list, name="S_list")
    if len(A) != len(S):
        raise TrackError(f"{len(A)} appearance observations but {len(S)} speech observations")
    for i, (a, s) in enumerate(zip(A, S)):
        if a.shape[0] != s.shape[0]:
            raise TrackError(
                f"observation {i}: appearance has {a.shape[0]} frames, speech {s.shape[0]}; "
                "both must be 50 Hz tracks of the same length (interpolate appearance to 50 Hz)"
            )
    return A, S
