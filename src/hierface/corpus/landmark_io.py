"""Exporting a corpus's landmarks, and importing corrected ones.

Export writes the documented landmark CSV (``frame,x0,y0,...,x67,y67``; see
:mod:`hierface.landmarks.formats`) or a folder of iBUG ``.pts`` files named by
frame index. Import reads the same formats and replaces the landmarks of the
frames it names — the thesis's "manually check and correct" step (4.3.2) —
marking them as hand-labelled (confidence 1, face present) and recording the
edit in the manifest.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from hierface.corpus.store import Corpus
from hierface.errors import CorpusError
from hierface.io.files import read_npz, sha1_of_file, write_json, write_npz
from hierface.landmarks.formats import read_seed_landmarks, write_landmark_csv, write_pts


def parse_frame_ranges(text: str | None, n_frames: int) -> list[int]:
    """``"0-9,20,30-31"`` -> frame indices; ``None`` -> every frame."""
    if text is None:
        return list(range(n_frames))
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                a, b = (int(v) for v in part.split("-", 1))
                out.extend(range(a, b + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise CorpusError(f"cannot read frame range {part!r}; use e.g. 0-9,20,30-31") from None
    bad = [f for f in out if not 0 <= f < n_frames]
    if bad:
        raise CorpusError(f"frame(s) {bad[:5]} are outside the corpus (0 .. {n_frames - 1})")
    return out


def export_landmarks(corpus: Corpus, out: str | os.PathLike, *, fmt: str = "csv", frames: list[int] | None = None) -> int:
    """Write the landmarks of ``frames`` (default all with a face); return how many were written."""
    frames = list(range(corpus.n_frames)) if frames is None else frames
    frames = [f for f in frames if not corpus.no_face[f]]
    out = Path(out)
    if fmt == "csv":
        write_landmark_csv(out, {f: corpus.landmarks[f] for f in frames})
    elif fmt == "pts":
        out.mkdir(parents=True, exist_ok=True)
        for f in frames:
            write_pts(out / f"{f:06d}.pts", corpus.landmarks[f])
    else:
        raise CorpusError(f"unknown landmark format {fmt!r}; use csv or pts")
    return len(frames)


def import_landmarks(corpus_dir: str | os.PathLike, source: str | os.PathLike) -> int:
    """Replace landmarks of the frames in ``source`` (CSV or ``.pts`` folder); return how many."""
    corpus = Corpus(corpus_dir)
    labelled = read_seed_landmarks(source)
    bad = [f for f in labelled if not 0 <= f < corpus.n_frames]
    if bad:
        raise CorpusError(f"{source}: frame(s) {bad[:5]} are outside the corpus (0 .. {corpus.n_frames - 1})")
    arrays = read_npz(corpus.root / "landmarks.npz")
    for f, pts in labelled.items():
        arrays["landmarks"][f] = pts
        arrays["confidence"][f] = 1.0
        arrays["no_face"][f] = False
    write_npz(corpus.root / "landmarks.npz", arrays)
    manifest = dict(corpus.manifest)
    edits = list(manifest.get("landmark_edits", []))
    p = Path(source)
    edits.append({"source": str(p.resolve()), "sha1": sha1_of_file(p) if p.is_file() else None,
                  "n_frames": len(labelled), "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
    manifest["landmark_edits"] = edits
    manifest["n_frames_without_face"] = int(arrays["no_face"].sum())
    keep = ~arrays["no_face"]
    manifest["mean_confidence"] = float(np.mean(arrays["confidence"][keep])) if keep.any() else 0.0
    write_json(corpus.root / "manifest.json", manifest)
    return len(labelled)
