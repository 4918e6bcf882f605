"""Time the speech stage's SAM and HMCM fits on a trained model's own training set, and compare two runs.

    python benchmarks/bench_speech_fit.py fit MODEL --out fit.npz [--methods sam,hmcm]
        # the model's speech-node tracks and corpus audio -> the training set (speech model as
        # `hierface train` fits it), then SAM(120) and HMCM(120) fitted with one BLAS thread;
        # CPU and wall seconds printed, every fitted array saved in fit.npz
    PYTHONPATH=OTHER_CHECKOUT/src python benchmarks/bench_speech_fit.py fit MODEL --out old.npz
        # the same with another checkout's code (e.g. before a change)
    python benchmarks/bench_speech_fit.py compare old.npz fit.npz [--json NAME]
        # CPU-time ratios and the largest relative difference of every fitted array (integer
        # arrays - cluster labels, state members - must be equal); JSON to benchmarks/results/

CPU seconds are the figure to compare on a shared host (wall time depends on the other load).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"


def cmd_fit(args: argparse.Namespace) -> None:
    from threadpoolctl import threadpool_limits

    from hierface.hierarchy.model import HierarchicalModel
    from hierface.synthesis.hmcm import HMCM
    from hierface.synthesis.pipeline import build_training_set
    from hierface.synthesis.sam import SAM
    from hierface.synthesis.stage import model_corpus, node_observations, speech_node

    model = HierarchicalModel.load(args.model, check_stages=False)
    corpus = model_corpus(model, args.corpus)
    data, _ = build_training_set(node_observations(model, corpus, speech_node(model)))
    out: dict[str, np.ndarray] = {}
    with threadpool_limits(1):
        for name in args.methods.split(","):
            est = SAM(n_clusters=args.k) if name == "sam" else HMCM(n_states=args.k)
            cpu, wall = time.process_time(), time.perf_counter()
            est.fit(data.appearance, data.speech)
            out[f"{name}.cpu_s"] = np.asarray(time.process_time() - cpu)
            out[f"{name}.wall_s"] = np.asarray(time.perf_counter() - wall)
            print(f"{name}: {float(out[name + '.cpu_s']):.1f} s CPU, {float(out[name + '.wall_s']):.1f} s wall",
                  flush=True)
            for key, value in est.to_arrays().items():
                if value.dtype.kind in "fiub":
                    out[f"{name}.{key}"] = value
    out["n_frames"] = np.asarray(sum(len(a) for a in data.appearance))
    np.savez(args.out, **out)
    print(f"wrote {args.out}")


def _differences(a: np.lib.npyio.NpzFile, b: np.lib.npyio.NpzFile, method: str) -> dict:
    worst, unequal_int = 0.0, []
    for key in a.files:
        if not key.startswith(method + ".") or key.endswith(("cpu_s", "wall_s")) or key not in b.files:
            continue
        x, y = a[key], b[key]
        if x.shape != y.shape:
            unequal_int.append(f"{key} (shape {x.shape} vs {y.shape})")
        elif x.dtype.kind in "iub":
            if np.any(x != y):
                unequal_int.append(key)
        elif x.size:
            scale = max(float(np.nanmax(np.abs(x))), 1e-300)
            worst = max(worst, float(np.nanmax(np.abs(x - y))) / scale)
    return {"max_relative_difference": worst, "unequal_integer_arrays": unequal_int}


def cmd_compare(args: argparse.Namespace) -> None:
    a, b = np.load(args.before), np.load(args.after)
    methods = sorted({k.split(".")[0] for k in b.files if k.endswith(".cpu_s")})
    res = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "cpu": _cpu(),
           "cores": os.cpu_count(), "commit": _commit(), "n_frames_50hz": int(b["n_frames"]),
           "before": args.before, "after": args.after, "methods": {}}
    for m in methods:
        row = {"cpu_s_before": round(float(a[f"{m}.cpu_s"]), 1), "cpu_s_after": round(float(b[f"{m}.cpu_s"]), 1),
               "wall_s_before": round(float(a[f"{m}.wall_s"]), 1), "wall_s_after": round(float(b[f"{m}.wall_s"]), 1)}
        row["cpu_speedup"] = round(row["cpu_s_before"] / max(row["cpu_s_after"], 1e-9), 2)
        row.update(_differences(a, b, m))
        res["methods"][m] = row
        print(f"{m}: CPU {row['cpu_s_before']} s -> {row['cpu_s_after']} s ({row['cpu_speedup']}x); largest "
              f"relative difference {row['max_relative_difference']:.1e}; unequal integer arrays: "
              f"{row['unequal_integer_arrays'] or 'none'}")
    RESULTS.mkdir(exist_ok=True)
    dest = RESULTS / f"{args.json}.json"
    dest.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {dest}")


def _cpu() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).resolve().parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("fit")
    f.add_argument("model")
    f.add_argument("--corpus", help="the model's corpus, if it has moved")
    f.add_argument("--out", required=True)
    f.add_argument("--methods", default="sam,hmcm")
    f.add_argument("--k", type=int, default=120, help="clusters / states (default 120, as hierface train)")
    f.set_defaults(func=cmd_fit)
    c = sub.add_parser("compare")
    c.add_argument("before")
    c.add_argument("after")
    c.add_argument("--json", default="speech_fit", help="results file name (default speech_fit)")
    c.set_defaults(func=cmd_compare)
    args = ap.parse_args()
    args.func(args)


if __name__ == "__main__":
    sys.exit(main())
