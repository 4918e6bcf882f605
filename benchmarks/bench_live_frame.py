"""CPU of one live frame as a ``hierface serve`` session makes it: reconstruct, composite, JPEG.

Usage::

    .venv/bin/python benchmarks/bench_live_frame.py --model bench_work/m2 [--frames 100] [--repeats 3] \\
        [--chroma-steps 1,2] --json benchmarks/results/live_frame.json

For each ``chroma_step`` (1: every texture element's chroma; 2: the chroma at the frame's resolution,
what sessions use since 2c787cb) a renderer is made as a session makes it (corpus background played
back and forth, no look-up table smoothing) and warmed up. Then, alternating between them, each renders
``--frames`` frames of random appearance parameters (0.7 s.d. per mode, the same for every renderer) one
at a time, composites them over the background and JPEG-encodes them (quality 80). The figure is the
process CPU per frame (``time.process_time``; BLAS and OpenCV threads left as ``hierface serve`` leaves
them, no thread variables needed), medians over ``--repeats``, and
its ratio to the first step's; the JPEG frames of one parameter set are compared too. The CPU model
and commit are recorded: wall times on a shared host mean little, CPU per frame transfers.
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


def measure(model_dir: str, *, steps: list[int], frames: int, repeats: int, seed: int = 0) -> dict:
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
    ms: dict[int, list[float]] = {s: [] for s in steps}
    first: dict[int, np.ndarray] = {}
    for _ in range(repeats):
        for s, r in renderers.items():
            t = time.process_time()
            for i, rec in enumerate(r.rec.stream(iter(params), batch=1)):
                jpeg = _frame_jpeg(r, rec, i)
                if i == 0 and s not in first:
                    first[s] = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).astype(np.int16)
            ms[s].append((time.process_time() - t) / frames * 1000)
    base = statistics.median(ms[steps[0]])
    rows = {str(s): {"cpu_ms_per_frame": [round(x, 3) for x in v], "median_ms": round(statistics.median(v), 3),
                     "ratio": round(statistics.median(v) / base, 3),
                     "jpeg_mean_abs_diff": round(float(np.abs(first[s] - first[steps[0]]).mean()), 4),
                     "jpeg_max_abs_diff": int(np.abs(first[s] - first[steps[0]]).max())} for s, v in ms.items()}
    return {"frames": frames, "repeats": repeats, "chroma_steps": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--chroma-steps", default="1,2")
    ap.add_argument("--json")
    args = ap.parse_args()
    steps = [int(x) for x in args.chroma_steps.split(",")]
    if not steps or min(steps) < 1 or args.frames < 1 or args.repeats < 1:
        raise SystemExit("--chroma-steps, --frames and --repeats must be positive")
    result = measure(args.model, steps=steps, frames=args.frames, repeats=args.repeats)
    from bench_scale import cpu_model, git_commit  # same folder

    out = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "cpu": cpu_model(), "commit": git_commit(),
           "model": args.model, **result}
    for s, row in result["chroma_steps"].items():
        print(f"chroma_step {s}: {row['median_ms']:.2f} ms of CPU per frame ({row['ratio']:.3f}x), "
              f"JPEG differs by {row['jpeg_mean_abs_diff']:.3f} on average")
    dest = Path(args.json) if args.json else RESULTS / "live_frame.json"
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {dest}")


if __name__ == "__main__":
    main()
