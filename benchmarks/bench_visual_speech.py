"""How well the mouth follows the speech: `hierface evaluate` on GRID s1, cross-validated and held out.

Runs the commands a user runs (``hierface corpus build``, ``hierface train``, ``hierface evaluate``) from
a fresh clone after ``make install``; everything it builds goes under ``--work`` (default
``bench_work/``, reused on a rerun)::

    .venv/bin/python benchmarks/bench_visual_speech.py                 # 10-fold CV on train + the 20 dev clips
    .venv/bin/python benchmarks/bench_visual_speech.py --max-folds 3   # quicker: the first 3 folds
    .venv/bin/python benchmarks/bench_visual_speech.py --skip-cv       # quickest: the 20 dev clips only

``--train-corpus``/``--dev-corpus`` use corpora built before (``hierface corpus build``), ``--model`` a
model folder trained before (``hierface train`` then only refits a speech stage that is not up to
date), and ``--reuse-evaluations`` reads an ``eval_dev``/``eval_cv`` folder under ``--work`` that a
run of the same ``hierface evaluate`` command already wrote instead of evaluating again.

It prints, per protocol, every method's errors as ratios to the same run's ``mean_mouth`` and the
checks of the visual-speech goals (shape RMS <= 0.80x and luminance RMS <= 0.85x the mean mouth,
mouth-opening r >= 0.85 and >= 0.35 above ``mismatched_audio``, |A/V offset| <= 0.5 frame; the
real-mouth method's opening amplitude within 0.8-1.2 while it beats ``mean_mouth`` and
``nearest_frame`` on shape RMS; the default method's silence error at most half of the HMCM's),
and writes them to ``benchmarks/results/visual_speech.json`` (``--json`` to choose).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "grid_s1"
HIERFACE = [sys.executable, "-m", "hierface.cli"]
METHODS = "select,regress,hmcm,sam,hmcm_hybrid,nearest_frame,mean_mouth,mismatched_audio"


def run(args: list[str], log: Path) -> float:
    """Run one hierface command, its output to ``log``; return its wall time."""
    t0 = time.perf_counter()
    with open(log, "a", encoding="utf-8") as fh:
        fh.write("$ hierface " + " ".join(args) + "\n")
        fh.flush()
        proc = subprocess.run(HIERFACE + args, stdout=fh, stderr=subprocess.STDOUT)
    if proc.returncode:
        raise SystemExit(f"hierface {' '.join(args)} failed (exit {proc.returncode}); see {log}")
    return time.perf_counter() - t0


def ensure_corpus(work: Path, split: str, log: Path) -> Path:
    out = work / f"s1_{split}"
    videos = sorted(str(p) for p in (DATA / split).glob("*.mpg"))
    if not videos:
        raise SystemExit(f"no GRID s1 {split} clips in {DATA / split}")
    run(["-q", "corpus", "build", *videos, "--align-dir", str(DATA / split), "--out", str(out), "--jobs", "2"], log)
    return out


def ratios(metrics: dict) -> dict:
    base = metrics["mean_mouth"]
    out = {}
    for method, m in metrics.items():
        if not isinstance(m, dict) or "n_observations" not in m:
            continue
        row = {k: m[k]["mean"] for k in ("rms_shape_px", "rms_luminance", "lmd_px", "mouth_open_corr",
                                         "av_offset_frames", "opening_amplitude_ratio", "silence_opening_px")}
        row["shape_ratio"] = m["rms_shape_px"]["mean"] / base["rms_shape_px"]["mean"]
        row["luminance_ratio"] = m["rms_luminance"]["mean"] / base["rms_luminance"]["mean"]
        row["n"] = m["n_observations"]
        out[method] = row
    return out


def checks(rows: dict, *, best: str, real: str = "select", default: str = "select") -> dict:
    mis = rows.get("mismatched_audio", {}).get("mouth_open_corr", float("nan"))
    b = rows[best]
    r = rows.get(real, {})
    return {
        "best_method": best,
        "shape_ratio<=0.80": b["shape_ratio"] <= 0.80,
        "luminance_ratio<=0.85": b["luminance_ratio"] <= 0.85,
        "open_r>=0.85": b["mouth_open_corr"] >= 0.85,
        "open_r-mismatched>=0.35": b["mouth_open_corr"] - mis >= 0.35,
        "|av_offset|<=0.5": abs(b["av_offset_frames"]) <= 0.5,
        "real_mouth_amplitude_in_0.8-1.2": 0.8 <= r.get("opening_amplitude_ratio", float("nan")) <= 1.2,
        "real_mouth_beats_mean_and_nearest_on_shape": (r.get("rms_shape_px", 9e9) < rows["mean_mouth"]["rms_shape_px"]
                                                      and r.get("rms_shape_px", 9e9)
                                                      < rows.get("nearest_frame", {}).get("rms_shape_px", 9e9)),
        "default_silence<=half_hmcm": (rows.get(default, {}).get("silence_opening_px", 9e9)
                                       <= 0.5 * rows.get("hmcm", {}).get("silence_opening_px", float("nan"))),
    }


def table(rows: dict) -> str:
    cols = ["n", "shape_ratio", "luminance_ratio", "rms_shape_px", "rms_luminance", "lmd_px", "mouth_open_corr",
            "av_offset_frames", "opening_amplitude_ratio", "silence_opening_px"]
    lines = ["| method | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for method, row in rows.items():
        lines.append(f"| {method} | " + " | ".join(f"{row[c]:.3g}" if isinstance(row[c], float) else str(row[c])
                                                   for c in cols) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", default=str(ROOT / "bench_work"), help="where corpora, model and evaluations go")
    ap.add_argument("--folds", type=int, default=10)
    ap.add_argument("--max-folds", type=int, help="run only the first N folds")
    ap.add_argument("--methods", default=METHODS)
    ap.add_argument("--cv-methods", help="methods of the cross-validation (default: --methods)")
    ap.add_argument("--skip-cv", action="store_true", help="held-out dev clips only")
    ap.add_argument("--train-corpus", help="an existing corpus of grid_s1/train (default: build it under --work)")
    ap.add_argument("--dev-corpus", help="an existing corpus of grid_s1/dev (default: build it under --work)")
    ap.add_argument("--model", help="an existing model folder to train into (default: --work/m2)")
    ap.add_argument("--reuse-evaluations", action="store_true",
                    help="read --work/eval_dev and eval_cv where their metrics.json exists")
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "visual_speech.json"),
                    help="results file (default benchmarks/results/visual_speech.json)")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    log = work / "bench_visual_speech.log"
    train = Path(args.train_corpus) if args.train_corpus else ensure_corpus(work, "train", log)
    dev = Path(args.dev_corpus) if args.dev_corpus else ensure_corpus(work, "dev", log)
    model = Path(args.model) if args.model else work / "m2"
    t_train = run(["-q", "train", str(train), "--hierarchy", "model2", "--out", str(model)], log)
    results = {"host": {"cpu": _cpu(), "python": platform.python_version()}, "commit": _commit(),
               "date": time.strftime("%Y-%m-%d"), "train_s": round(t_train, 1), "protocols": {}}
    protocols = [("dev", ["--model", str(model), "--test-corpus", str(dev), "--method", args.methods])]
    if not args.skip_cv:
        cv = [str(train), "--model", str(model), "--folds", str(args.folds), "--method",
              args.cv_methods or args.methods]
        if args.max_folds:
            cv += ["--max-folds", str(args.max_folds)]
        protocols.append(("cv", cv))
    for name, extra in protocols:
        out = work / f"eval_{name}"
        reuse = args.reuse_evaluations and (out / "metrics.json").exists()
        secs = 0.0 if reuse else run(["-q", "evaluate", *extra, "--out", str(out)], log)
        metrics = json.loads((out / "metrics.json").read_text())
        rows = ratios(metrics)
        driven = [m for m in rows if m not in ("mean_mouth", "nearest_frame", "mismatched_audio")]
        best = min(driven, key=lambda m: rows[m]["shape_ratio"] + rows[m]["luminance_ratio"])
        results["protocols"][name] = {"seconds": round(secs, 1) if not reuse else None, "methods": rows,
                                      "checks": checks(rows, best=best),
                                      "command": "hierface evaluate " + " ".join(extra)}
        print(f"\n## {name} ({rows['mean_mouth']['n']} observations, {secs:.0f} s)\n")
        print(table(rows))
        print("\n" + "\n".join(f"- {k}: {v}" for k, v in results["protocols"][name]["checks"].items()))
    dest = Path(args.json)
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    print(f"\nwrote {dest}")


def _cpu() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        name = next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
        cores = next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("CPU(s)"))
        return f"{name}, {cores} CPUs"
    except (OSError, StopIteration):
        return platform.processor() or "unknown"


def _commit() -> str:
    proc = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return proc.stdout.strip() or "unknown"


if __name__ == "__main__":
    main()
