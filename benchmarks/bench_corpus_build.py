"""Corpus build speed on GRID s1: landmarker frames/s and the whole `corpus build`.

Prints a table and writes JSON. Usage::

    .venv/bin/python benchmarks/bench_corpus_build.py [--clips N] [--jobs 2] [--json out.json]

Measures, in one run on the same clips:
- dlib detect-every-frame (one process) frames/s — the baseline;
- dlib detect-and-track (one process) frames/s;
- the whole ``build_corpus`` (decode + landmark + audio + write) with ``--jobs``
  workers, frames/s, and its ratio to the baseline.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

from hierface.corpus.build import build_corpus  # noqa: E402
from hierface.io import media  # noqa: E402
from hierface.landmarks.dlib68 import DlibLandmarker  # noqa: E402

from bench_visual_speech import _commit, _cpu  # noqa: E402  (a sibling script: benchmarks/ is on sys.path)

GRID = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid_s1" / "train"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--clips", type=int, default=180, help="number of GRID training clips for the build")
    ap.add_argument("--landmarker-clips", type=int, default=12, help="clips for the single-process landmarker timings")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3, help="repeats of the landmarker timings (median reported)")
    ap.add_argument("--json", default="bench_corpus_build.json")
    args = ap.parse_args()
    clips = sorted(GRID.glob("*.mpg"))
    if not clips:
        print(f"no GRID clips at {GRID}", file=sys.stderr)
        return 1
    sample = clips[: args.landmarker_clips]
    frames = [f for c in sample for f in media.iter_frames(c)]
    lm = DlibLandmarker()
    det, trk = [], []
    for _ in range(args.repeats):
        t = time.perf_counter()
        for f in frames:
            lm.detect(f)
        det.append(len(frames) / (time.perf_counter() - t))
        lm.reset()
        t = time.perf_counter()
        for f in frames:
            lm(f)
        trk.append(len(frames) / (time.perf_counter() - t))
    tmp = Path(tempfile.mkdtemp(prefix="bench_corpus_"))
    try:
        t = time.perf_counter()
        report = build_corpus(clips[: args.clips], tmp / "c", align_dir=GRID, jobs=args.jobs, progress=False)
        build_s = time.perf_counter() - t
        n = report.corpus.n_frames
        info = report.corpus.info()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    result = {
        "machine": f"{platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "cpu": _cpu(), "commit": _commit(), "load_average": [round(x, 2) for x in os.getloadavg()],
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "landmarker_frames": len(frames),
        "dlib_detect_every_frame_fps_median": statistics.median(det),
        "dlib_detect_and_track_fps_median": statistics.median(trk),
        "build_clips": min(args.clips, len(clips)),
        "build_frames": n,
        "build_jobs": args.jobs,
        "build_seconds": build_s,
        "build_fps": n / build_s,
        "build_fps_over_detect_baseline": (n / build_s) / statistics.median(det),
        "n_frames_without_face": info["n_frames_without_face"],
    }
    print(f"{'measure':<40}{'value':>12}")
    for k, v in result.items():
        print(f"{k:<40}{v:>12.2f}" if isinstance(v, float) else f"{k:<40}{v!s:>12}")
    Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
