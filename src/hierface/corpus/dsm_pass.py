"""The thesis's DSM tracker as a corpus-build stage (``--landmarker dsm``).

Two uses (Sec. 4.3.2):

* **Refinement** (no seed landmarks): the pretrained detector has already
  landmarked every frame. A subject-specific DSM tracker is trained on a
  spread of confident detector frames, then every frame is tracked starting
  from the previous frame's refined solution, with the detector's landmarks
  for that frame as an extra start (the lowest error wins).
* **Standalone** (``--seed-landmarks``): a few hand-labelled frames seed the
  bootstrapping loop of 4.3.2 (train, track a batch, rebuild, repeat) over
  the whole corpus; the detector's output is not used.

The refinement pass checkpoints per source video under ``OUT/work`` so an
interrupted build resumes. Frames are decoded lazily from the sources, with
a small cache, so nothing holds the whole video in memory.
"""

from __future__ import annotations

import logging
import os
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from hierface.corpus.store import Source
from hierface.errors import CorpusError
from hierface.io import media
from hierface.io.files import read_npz, write_npz

log = logging.getLogger(__name__)


class LazyGreyFrames(Sequence):
    """Random access to the grey frames of concatenated sources, decoding a source at a time."""

    def __init__(self, videos: Sequence[Path], sources: Sequence[Source], *, cache_sources: int = 4) -> None:
        self._videos = list(videos)
        self._sources = list(sources)
        self._offsets = np.array([s.frame_offset for s in sources])
        self._cache: OrderedDict[int, list[np.ndarray]] = OrderedDict()
        self._cache_sources = cache_sources
        self._n = sum(s.n_frames for s in sources)

    def __len__(self) -> int:
        return self._n

    def _source_frames(self, k: int) -> list[np.ndarray]:
        if k in self._cache:
            self._cache.move_to_end(k)
            return self._cache[k]
        from hierface.landmarks.dsm import to_gray

        frames = [np.asarray(to_gray(f)) for f in media.iter_frames(self._videos[k])]
        self._cache[k] = frames
        while len(self._cache) > self._cache_sources:
            self._cache.popitem(last=False)
        return frames

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(self._n))]
        if not 0 <= i < self._n:
            raise IndexError(i)
        k = int(np.searchsorted(self._offsets, i, side="right") - 1)
        return self._source_frames(k)[i - self._sources[k].frame_offset]


def _tracker(options: dict):
    from hierface.landmarks.dsm import DSMTracker

    allowed = {"r", "k", "patch_step", "max_iter", "seed", "normalize", "combine"}
    unknown = set(options) - allowed
    if unknown:
        raise CorpusError(f"unknown DSM option(s): {', '.join(sorted(unknown))}")
    return DSMTracker(patch_step=options.get("patch_step", 2), **{k: v for k, v in options.items() if k != "patch_step"})


def run_dsm_pass(videos: Sequence[Path], sources: Sequence[Source], lm: dict[str, np.ndarray], *,
                 seed_landmarks: str | os.PathLike | None, work: Path, progress: bool,
                 options: dict, n_train: int = 200) -> dict[str, np.ndarray]:
    """Return ``lm`` with its landmarks replaced by the DSM tracker's."""
    from hierface.progress import progress_bar

    frames = LazyGreyFrames(videos, sources)
    n = len(frames)
    tracker = _tracker(options)
    out = {k: v.copy() for k, v in lm.items()}
    if seed_landmarks is not None:
        from hierface.landmarks.formats import read_seed_landmarks

        seeds = read_seed_landmarks(seed_landmarks)
        bad = [f for f in seeds if not 0 <= f < n]
        if bad:
            raise CorpusError(f"{seed_landmarks}: seed frame(s) {bad[:5]} are outside the corpus (0 .. {n - 1})")
        log.info("DSM bootstrap from %d labelled frame(s) over %d frames", len(seeds), n)
        pts = tracker.bootstrap(frames, seeds, progress=progress)
        out["landmarks"] = pts.astype(np.float32)
        out["no_face"] = ~np.isfinite(pts).all(axis=(1, 2))
        out["confidence"] = np.where(out["no_face"], 0.0, 1.0).astype(np.float32)
        return out

    good = np.flatnonzero(~lm["no_face"])
    if len(good) < 10:
        raise CorpusError("DSM refinement needs at least 10 frames where the detector found a face")
    train = good[np.unique(np.linspace(0, len(good) - 1, min(n_train, len(good))).round().astype(int))]
    log.info("training the DSM tracker on %d detector-landmarked frames", len(train))
    tracker.fit([frames[int(i)] for i in train], lm["landmarks"][train])
    refined = out["landmarks"]
    with progress_bar(total=n, desc="DSM refine", unit="frame", enabled=progress) as bar:
        for k, src in enumerate(sources):
            ckpt = work / f"dsm_{src.sha1[:16]}.npz"
            sl = slice(src.frame_offset, src.frame_offset + src.n_frames)
            if ckpt.exists():
                refined[sl] = read_npz(ckpt)["landmarks"]
                bar.update(src.n_frames)
                continue
            prev = None
            for i in range(sl.start, sl.stop):
                hint = lm["landmarks"][i]
                if not np.isfinite(hint).all():
                    prev = None  # no face here; restart from the detector at the next face
                    bar.update(1)
                    continue
                pts, _ = tracker.track_frame(frames[i], previous=hint if prev is None else prev, hint=hint)
                refined[i] = pts
                prev = pts
                bar.update(1)
            write_npz(ckpt, {"landmarks": refined[sl]}, compress=False)
    return out
