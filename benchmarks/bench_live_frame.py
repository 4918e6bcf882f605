"""CPU of one live frame as a ``hierface serve`` session makes it: reconstruct, composite, JPEG.

Usage::

    .venv/bin/python benchmarks/bench_live_frame.py --model bench_work/m2 [--frames 100] [--repeats 3] \\
        [--chroma-steps 1,2] [--threads 1,2,default] [--batches 1,2,3,4,8] --json benchmarks/results/live_frame.json

For each ``chroma_step`` (1: every texture element's chroma; 2: the chroma at the frame's resolution,
what sessions use since 2c787cb) a renderer is made as a session makes it (corpus background played
back and forth, no look-up table smoothing) and warmed up. Then, alternating between them, each renders
``--frames`` frames of random appearance parameters (0.7 s.d. per mode, the same for every renderer) one
at a time, composites them over the background and JPEG-encodes them (quality 80). The figure is the
process CPU per frame (``time.process_time``), medians over ``--repeats``, and
its ratio to the first step's; the JPEG frames of one parameter set are compared too. The CPU model
and commit are recorded: wall times on a shared host mean little, CPU per frame transfers.

``--threads`` repeats the loop (interleaved) under several thread budgets: ``1`` is what
``hierface serve`` holds (``hierface.cluster.budget.hold_thread_budget(1)``: BLAS, OpenMP and
OpenCV at one thread each), ``2`` two threads each, ``default`` the libraries' own defaults (a
thread per core; no thread variables needed). ``chroma_steps`` reports the first budget given,
``threads`` every budget at the last chroma step, with the wall time per frame beside the CPU.
``--batches`` times the same frames reconstructed in batches of each size (what a session does when
that many frames are due together, ``hierface serve --batch``), interleaved, first budget, last step.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"


def _frame_jpeg(renderer, rec, i: int) -> bytes:
    import cv2

    bgf = renderer.background[i] if renderer.background is not None else None
    if bgf is None:
        img = renderer.composite(rec, renderer.plain, None).image
    elif bgf.landmarks is None:
        img = renderer.composite(rec, np.asarray(bgf.image), None).image
    else:
        img = renderer.composite(rec, bgf.image, bgf.landmarks, index=bgf.index).image
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [int(cv2.IMWRITE_JPEG_QUALITY), 80])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def _budget(threads: str):
    """Hold the thread budget ``threads`` ("default": the libraries' own); returns an undo callable."""
    import cv2

    from hierface.cluster.budget import hold_thread_budget

    if threads == "default":
        return lambda: None
    old_cv = cv2.getNumThreads()
    limiter = hold_thread_budget(int(threads))

    def undo() -> None:
        limiter.restore_original_limits()
        cv2.setNumThreads(old_cv)
    return undo


def measure(model_dir: str, *, steps: list[int], frames: int, repeats: int, threads: list[str] | None = None,
            batches: list[int] | None = None, seed: int = 0) -> dict:
    import cv2

    from hierface.hierarchy.model import HierarchicalModel
    from hierface.render.renderer import make_renderer

    model = HierarchicalModel.load(model_dir)
    rng = np.random.default_rng(seed)
    sds = {n: np.asarray(model.node_model(n).appearance.std_) for n in model.node_names}
    params = [{n: 0.7 * sd * rng.standard_normal(sd.size) for n, sd in sds.items()} for _ in range(frames)]
    renderers = {s: make_renderer(model, fps=25, background="corpus", background_mode="pingpong",
                                  lut_smoothing=False, chroma_step=s) for s in steps}
    for r in renderers.values():
        r.warm_up()
    threads = threads or ["1"]
    ms: dict[tuple[str, int], list[float]] = {(b, s): [] for b in threads for s in steps}
    wall: dict[tuple[str, int], list[float]] = {k: [] for k in ms}
    first: dict[int, np.ndarray] = {}
    for _ in range(repeats):
        for b in threads:
            undo = _budget(b)
            try:
                for s, r in renderers.items():
                    t, w = time.process_time(), time.perf_counter()
                    for i, rec in enumerate(r.rec.stream(iter(params), batch=1)):
                        jpeg = _frame_jpeg(r, rec, i)
                        if i == 0 and s not in first:
                            first[s] = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).astype(np.int16)
                    ms[b, s].append((time.process_time() - t) / frames * 1000)
                    wall[b, s].append((time.perf_counter() - w) / frames * 1000)
            finally:
                undo()
    b0, s_last = threads[0], steps[-1]
    by_batch = {}
    if batches:
        undo = _budget(b0)
        try:
            r = renderers[s_last]
            cpu: dict[int, list[float]] = {n: [] for n in batches}
            for _ in range(repeats):
                for n in batches:  # interleaved: every batch size in every repeat
                    t = time.process_time()
                    for i, rec in enumerate(r.rec.stream(iter(params), batch=n)):
                        _frame_jpeg(r, rec, i)
                    cpu[n].append((time.process_time() - t) / frames * 1000)
        finally:
            undo()
        one = statistics.median(cpu[batches[0]])
        by_batch = {str(n): {"chroma_step": s_last, "cpu_ms_per_frame": [round(x, 3) for x in cpu[n]],
                             "median_ms": round(statistics.median(cpu[n]), 3),
                             "ratio": round(statistics.median(cpu[n]) / one, 3)} for n in batches}
    base = statistics.median(ms[b0, steps[0]])
    rows = {str(s): {"cpu_ms_per_frame": [round(x, 3) for x in ms[b0, s]],
                     "median_ms": round(statistics.median(ms[b0, s]), 3),
                     "ratio": round(statistics.median(ms[b0, s]) / base, 3),
                     "jpeg_mean_abs_diff": round(float(np.abs(first[s] - first[steps[0]]).mean()), 4),
                     "jpeg_max_abs_diff": int(np.abs(first[s] - first[steps[0]]).max())} for s in steps}
    base_b = statistics.median(ms[b0, s_last])
    by_threads = {b: {"chroma_step": s_last, "cpu_ms_per_frame": [round(x, 3) for x in ms[b, s_last]],
                      "median_ms": round(statistics.median(ms[b, s_last]), 3),
                      "ratio": round(statistics.median(ms[b, s_last]) / base_b, 3),
                      "median_wall_ms": round(statistics.median(wall[b, s_last]), 3)} for b in threads}
    return {"frames": frames, "repeats": repeats, "thread_budget": b0, "chroma_steps": rows, "threads": by_threads,
            "batches": by_batch}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--chroma-steps", default="1,2")
    ap.add_argument("--threads", default="1", help="thread budgets to compare: 1 (as hierface serve holds), 2, ..., "
                                                   "default (the libraries' own); comma-separated")
    ap.add_argument("--batches", default="",
                    help="also time the frames reconstructed in batches of these sizes (e.g. 1,2,3,4,8: what "
                         "`hierface serve --batch B` does when B frames are due), at the last chroma step")
    ap.add_argument("--json")
    args = ap.parse_args()
    steps = [int(x) for x in args.chroma_steps.split(",")]
    threads = [x.strip() for x in args.threads.split(",")]
    if not steps or min(steps) < 1 or args.frames < 1 or args.repeats < 1:
        raise SystemExit("--chroma-steps, --frames and --repeats must be positive")
    if not all(b == "default" or (b.isdigit() and int(b) >= 1) for b in threads):
        raise SystemExit("--threads takes positive counts or 'default', comma-separated")
    batches = [int(x) for x in args.batches.split(",") if x.strip()]
    if batches and min(batches) < 1:
        raise SystemExit("--batches takes positive batch sizes, comma-separated")
    result = measure(args.model, steps=steps, frames=args.frames, repeats=args.repeats, threads=threads,
                     batches=batches)
    from bench_scale import cpu_model, git_commit  # same folder

    out = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "cpu": cpu_model(), "commit": git_commit(),
           "model": args.model, **result}
    for s, row in result["chroma_steps"].items():
        print(f"chroma_step {s} (threads {threads[0]}): {row['median_ms']:.2f} ms of CPU per frame ({row['ratio']:.3f}x), "
              f"JPEG differs by {row['jpeg_mean_abs_diff']:.3f} on average")
    for b, row in result["threads"].items():
        print(f"threads {b} (chroma_step {row['chroma_step']}): {row['median_ms']:.2f} ms of CPU per frame "
              f"({row['ratio']:.3f}x), {row['median_wall_ms']:.2f} ms wall")
    for n, row in result["batches"].items():
        print(f"batch {n} (chroma_step {row['chroma_step']}, threads {threads[0]}): {row['median_ms']:.2f} ms of CPU "
              f"per frame ({row['ratio']:.3f}x)")
    dest = Path(args.json) if args.json else RESULTS / "live_frame.json"
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {dest}")


if __name__ == "__main__":
    main()
