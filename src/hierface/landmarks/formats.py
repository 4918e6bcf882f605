"""Landmark file formats: iBUG ``.pts`` and a simple CSV.

Inside hierface landmarks are ``(68, 2)`` float32 arrays of pixel ``(x, y)``
coordinates in the iBUG 68-point scheme with **0-based** pixel centres: the
centre of the top-left pixel is ``(0, 0)``, as in OpenCV, dlib and numpy
indexing.

iBUG ``.pts``
    The 300-W / iBUG annotation format::

        version: 1
        n_points: 68
        {
        x y
        ...
        }

    Following the 300-W convention, coordinates in ``.pts`` files are
    **1-based** (the top-left pixel centre is ``(1, 1)``; the 300-W tools
    subtract one on loading). :func:`read_pts` therefore subtracts 1 from
    every coordinate and :func:`write_pts` adds 1, so that a round trip is
    exact and files exchanged with 300-W tools line up with the pixels.

Landmark CSV
    A header line ``frame,x0,y0,x1,y1,...,x67,y67`` followed by one row per
    labelled frame. ``frame`` is the 0-based index of the frame in the
    video/corpus; coordinates are 0-based pixels (the internal convention,
    no offset). Rows may come in any order but a frame may appear only once.
    Empty lines and lines starting with ``#`` are ignored.

Seed landmarks (:func:`read_seed_landmarks`) are either such a CSV file or a
directory of ``.pts`` files named by 0-based frame index (``000012.pts`` is
frame 12).
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from hierface.errors import InputFileError
from hierface.io.files import atomic_path

__all__ = [
    "N_POINTS",
    "PTS_OFFSET",
    "read_pts",
    "write_pts",
    "read_landmark_csv",
    "write_landmark_csv",
    "read_seed_landmarks",
]

N_POINTS = 68
"""Number of landmarks in the iBUG scheme."""

PTS_OFFSET = 1.0
"""Added to 0-based pixel coordinates when writing ``.pts`` (300-W files are 1-based)."""

_CSV_HEADER = "frame," + ",".join(f"x{i},y{i}" for i in range(N_POINTS))


def _check_points(points: np.ndarray, *, what: str) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.shape != (N_POINTS, 2):
        raise ValueError(f"{what}: landmarks must have shape ({N_POINTS}, 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what}: landmarks contain NaN or infinite values")
    return arr


def _read_text(path: Path) -> list[str]:
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise InputFileError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise InputFileError(f"{path}: is a directory, expected a landmark file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"{path}: cannot read landmark file ({exc})") from None


def _parse_float(text: str, *, path: Path, line_no: int) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InputFileError(f"{path}, line {line_no}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise InputFileError(f"{path}, line {line_no}: coordinate {text!r} is not finite")
    return value


def read_pts(path: str | os.PathLike) -> np.ndarray:
    """Read an iBUG ``.pts`` file with 68 points.

    Parameters
    ----------
    path
        The ``.pts`` file.

    Returns
    -------
    numpy.ndarray
        ``(68, 2)`` float32 0-based pixel ``(x, y)`` (1 is subtracted from the
        file's 1-based coordinates).

    Raises
    ------
    InputFileError
        If the file is missing or malformed; the message names the file and line.
    """
    path = Path(path)
    lines = _read_text(path)
    # Keep line numbers (1-based) of non-blank lines.
    rows = [(i + 1, ln.strip()) for i, ln in enumerate(lines) if ln.strip()]
    it = iter(rows)
    header: dict[str, str] = {}
    line_no = 0
    for line_no, text in it:
        if text == "{":
            break
        if ":" not in text:
            raise InputFileError(
                f"{path}, line {line_no}: expected a 'key: value' header line or '{{', got {text!r}"
            )
        key, _, value = text.partition(":")
        header[key.strip().lower()] = value.strip()
    else:
        raise InputFileError(f"{path}: no '{{' opening the point list; not an iBUG .pts file")
    if "n_points" not in header:
        raise InputFileError(f"{path}: header has no 'n_points:' line; not an iBUG .pts file")
    try:
        n_points = int(header["n_points"])
    except ValueError:
        raise InputFileError(f"{path}: n_points {header['n_points']!r} is not an integer") from None
    if n_points != N_POINTS:
        raise InputFileError(
            f"{path}: has {n_points} points; hierface needs the {N_POINTS}-point iBUG scheme"
        )
    points: list[tuple[float, float]] = []
    closed = False
    for line_no, text in it:
        if text == "}":
            closed = True
            break
        parts = text.split()
        if len(parts) != 2:
            raise InputFileError(f"{path}, line {line_no}: expected 'x y', got {text!r}")
        points.append(
            (_parse_float(parts[0], path=path, line_no=line_no), _parse_float(parts[1], path=path, line_no=line_no))
        )
    if not closed:
        raise InputFileError(f"{path}, line {line_no}: point list is not closed by '}}' (file truncated?)")
    for line_no, text in it:
        raise InputFileError(f"{path}, line {line_no}: unexpected text after '}}': {text!r}")
    if len(points) != N_POINTS:
        raise InputFileError(f"{path}: header says {N_POINTS} points but the list holds {len(points)}")
    return (np.asarray(points, dtype=np.float64) - PTS_OFFSET).astype(np.float32)


def write_pts(path: str | os.PathLike, points: np.ndarray) -> None:
    """Write 68 landmarks as an iBUG ``.pts`` file (atomically).

    Parameters
    ----------
    path
        Destination file.
    points
        ``(68, 2)`` 0-based pixel ``(x, y)``; 1 is added on writing (300-W convention).
    """
    arr = _check_points(points, what=str(path)) + PTS_OFFSET
    body = "\n".join(f"{x:.6f} {y:.6f}" for x, y in arr)
    text = f"version: 1\nn_points: {N_POINTS}\n{{\n{body}\n}}\n"
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def read_landmark_csv(path: str | os.PathLike) -> dict[int, np.ndarray]:
    """Read the landmark CSV format (see the module docstring).

    Returns
    -------
    dict
        ``{frame: (68, 2) float32}``, sorted by frame index.

    Raises
    ------
    InputFileError
        Missing file, wrong header, wrong number of columns, non-numeric or
        negative frame index, duplicated frame; the message names file and line.
    """
    path = Path(path)
    lines = _read_text(path)
    rows = [(i + 1, ln.strip()) for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")]
    if not rows:
        raise InputFileError(f"{path}: empty landmark CSV; expected the header {_CSV_HEADER[:30]}...")
    header_no, header = rows[0]
    names = [c.strip() for c in header.split(",")]
    if names != _CSV_HEADER.split(","):
        raise InputFileError(
            f"{path}, line {header_no}: bad header; expected 'frame,x0,y0,x1,y1,...,x67,y67' "
            f"({1 + 2 * N_POINTS} columns), got {len(names)} columns starting {header[:40]!r}"
        )
    out: dict[int, np.ndarray] = {}
    n_cols = 1 + 2 * N_POINTS
    for line_no, text in rows[1:]:
        cells = [c.strip() for c in text.split(",")]
        if len(cells) != n_cols:
            raise InputFileError(f"{path}, line {line_no}: {len(cells)} columns, expected {n_cols}")
        try:
            frame = int(cells[0])
        except ValueError:
            raise InputFileError(f"{path}, line {line_no}: frame {cells[0]!r} is not an integer") from None
        if frame < 0:
            raise InputFileError(f"{path}, line {line_no}: frame index {frame} is negative (frames are 0-based)")
        if frame in out:
            raise InputFileError(f"{path}, line {line_no}: frame {frame} appears twice")
        vals = [_parse_float(c, path=path, line_no=line_no) for c in cells[1:]]
        out[frame] = np.asarray(vals, dtype=np.float32).reshape(N_POINTS, 2)
    return dict(sorted(out.items()))


def write_landmark_csv(path: str | os.PathLike, landmarks: Mapping[int, np.ndarray]) -> None:
    """Write ``{frame: (68, 2)}`` landmarks in the CSV format, sorted by frame (atomically).

    Parameters
    ----------
    path
        Destination file.
    landmarks
        Mapping of 0-based frame index to ``(68, 2)`` 0-based pixel ``(x, y)``.
        A ``(F, 68, 2)`` array is not accepted here; use
        ``dict(enumerate(array))``.
    """
    lines = [_CSV_HEADER]
    for frame in sorted(landmarks):
        if int(frame) != frame or frame < 0:
            raise ValueError(f"frame index {frame!r} must be a non-negative integer")
        arr = _check_points(landmarks[frame], what=f"frame {frame}")
        lines.append(str(int(frame)) + "," + ",".join(f"{v:.6f}" for v in arr.ravel()))
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")


_PTS_NAME = re.compile(r"^(\d+)\.pts$", re.IGNORECASE)


def read_seed_landmarks(path: str | os.PathLike) -> dict[int, np.ndarray]:
    """Read hand-labelled seed landmarks for the DSM tracker.

    Parameters
    ----------
    path
        Either a landmark CSV file, or a directory of ``.pts`` files each named
        by its 0-based frame index (``000012.pts`` = frame 12). Other files in
        the directory are ignored; a ``.pts`` file whose name is not a number
        is an error.

    Returns
    -------
    dict
        ``{frame: (68, 2) float32}`` sorted by frame.

    Raises
    ------
    InputFileError
        Missing path, a bad file, or a directory with no ``.pts`` files.
    """
    path = Path(path)
    if not path.exists():
        raise InputFileError(f"{path}: not found; give a landmark CSV file or a directory of NNNNNN.pts files")
    if path.is_file():
        return read_landmark_csv(path)
    out: dict[int, np.ndarray] = {}
    for child in sorted(path.iterdir()):
        if child.suffix.lower() != ".pts":
            continue
        m = _PTS_NAME.match(child.name)
        if not m:
            raise InputFileError(
                f"{child}: seed .pts files must be named by 0-based frame index, e.g. 000012.pts"
            )
        frame = int(m.group(1))
        if frame in out:
            raise InputFileError(f"{child}: frame {frame} is given by more than one .pts file")
        out[frame] = read_pts(child)
    if not out:
        raise InputFileError(f"{path}: directory holds no .pts files (expected e.g. 000012.pts)")
    return dict(sorted(out.items()))
