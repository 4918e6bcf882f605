"""Benchmark the DSM tracker (thesis Sec. 4.3.2) against dlib on GRID s1 dev clips.

For each clip: decode all frames, landmark them with dlib (frontal face
detector + 68-point predictor, called directly here), train a DSMTracker on
every ``--train-every``-th frame of the *first* clip (dlib's landmarks as
labels), then refine every other frame of every clip (``hint`` = dlib's
landmarks, previous frame = the DSM solution). Reported: frames/s of dlib and
of the DSM refinement, and the DSM-vs-dlib mean distance (px) per region on
the non-training frames.

Usage::

    .venv/bin/python benchmarks/bench_dsm.py --clips 6 --frames 40 --patch-step 2 \
        --json benchmarks/results/dsm_dev6.json

It holds BLAS, OpenMP and OpenCV at one thread itself, as ``hierface corpus build``'s landmarking
workers do, so no thread variables are needed.

The JSON names the CPU (``lscpu``), the commit and the load average, beside the figures.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import time
from pathlib import Path

import av
import dlib
import numpy as np

from hierface.landmarks.dsm import DSMTracker
from hierface.landmarks.regions import default_regions

from bench_visual_speech import _commit, _cpu  # noqa: E402  (a sibling script: benchmarks/ is on sys.path)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid_s1" / "dev"


def predictor_path() -> str:
    spec = importlib.util.find_spec("face_recognition_models")
    assert spec is not None and spec.submodule_search_locations
    return os.path.join(list(spec.submodule_search_locations)[0], "models", "shape_predictor_68_face_landmarks.dat")


def decode(path: Path, limit: int | None) -> list[np.ndarray]:
    frames = []
    with av.open(str(path)) as container:
        for f in container.decode(video=0):
            frames.append(f.to_ndarray(format="rgb24"))
            if limit and len(frames) >= limit:
                break
    return frames


def dlib_landmarks(frames, detector, predictor) -> np.ndarray:
    out = np.zeros((len(frames), 68, 2), np.float32)
    last = None
    for i, fr in enumerate(frames):
        dets = detector(fr, 0)
        rect = max(dets, key=lambda d: d.area()) if len(dets) else last
        if rect is None:
            raise SystemExit(f"no face in frame {i}")
        last = rect
        sh = predictor(fr, rect)
        out[i] = [(p.x, p.y) for p in sh.parts()]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clips", type=int, default=2)
    ap.add_argument("--frames", type=int, default=None, help="frames per clip (default all 75)")
    ap.add_argument("--train-every", type=int, default=3)
    ap.add_argument("--patch-step", type=int, default=2)
    ap.add_argument("--max-iter", type=int, default=200)
    ap.add_argument("--no-hint", action="store_true", help="track from the previous frame only (standalone)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    from hierface.cluster.budget import hold_thread_budget

    hold_thread_budget(1)  # the budget of corpus build's landmarking workers

    clips = sorted(DATA.glob("*.mpg"))[: args.clips]
    detector = dlib.get_frontal_face_detector()
    predictor = dlib.shape_predictor(predictor_path())
    regions = default_regions()

    all_frames, all_dlib, t_dlib, n_dlib = [], [], 0.0, 0
    for clip in clips:
        frames = decode(clip, args.frames)
        t0 = time.perf_counter()
        lms = dlib_landmarks(frames, detector, predictor)
        t_dlib += time.perf_counter() - t0
        n_dlib += len(frames)
        all_frames.append(frames)
        all_dlib.append(lms)

    train_idx = list(range(0, len(all_frames[0]), args.train_every))
    tracker = DSMTracker(patch_step=args.patch_step, max_iter=args.max_iter, seed=0)
    t0 = time.perf_counter()
    tracker.fit([all_frames[0][i] for i in train_idx], all_dlib[0][train_idx])
    t_fit = time.perf_counter() - t0

    dist = {reg.name: [] for reg in regions}
    dist_all: list[float] = []
    per_clip = []
    t_dsm, n_dsm = 0.0, 0
    for c, (frames, lms) in enumerate(zip(all_frames, all_dlib)):
        hints = None if args.no_hint else lms
        t0 = time.perf_counter()
        res = list(tracker.track(frames, init=lms[0], hints=hints))
        t_dsm += time.perf_counter() - t0
        n_dsm += len(frames)
        out = np.array([r[0] for r in res])
        eval_idx = [i for i in range(len(frames)) if not (c == 0 and i in train_idx)]
        d = np.linalg.norm(out - lms, axis=-1)[eval_idx]  # (n, 68)
        for reg in regions:
            dist[reg.name].append(d[:, list(reg.indices)])
        dist_all.append(d)
        per_clip.append({"clip": clips[c].name, "frames": len(frames), "mean_px": float(d.mean())})

    report = {
        "machine": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu": _cpu(),
        "commit": _commit(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "clips": [p.name for p in clips],
        "settings": {
            "train_frames": len(train_idx),
            "patch_step": args.patch_step,
            "max_iter": args.max_iter,
            "hint": not args.no_hint,
            "regions": {reg.name: {"r": reg.r, "k": reg.k, "points": len(reg.indices)} for reg in regions},
        },
        "dlib_fps": n_dlib / t_dlib,
        "dsm_fit_seconds": t_fit,
        "dsm_fps": n_dsm / t_dsm,
        "dsm_vs_dlib_mean_px": {k: float(np.concatenate(v).mean()) for k, v in dist.items()},
        "dsm_vs_dlib_mean_px_all": float(np.concatenate(dist_all).mean()),
        "per_clip": per_clip,
    }
    print(f"{'quantity':<28}{'value':>10}")
    print(f"{'dlib frames/s':<28}{report['dlib_fps']:>10.2f}")
    print(f"{'DSM fit (s)':<28}{t_fit:>10.2f}")
    print(f"{'DSM frames/s':<28}{report['dsm_fps']:>10.3f}")
    for k, v in report["dsm_vs_dlib_mean_px"].items():
        print(f"{'DSM-dlib px ' + k:<28}{v:>10.2f}")
    print(f"{'DSM-dlib px all 68':<28}{report['dsm_vs_dlib_mean_px_all']:>10.2f}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
