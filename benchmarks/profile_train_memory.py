"""Which of training's in-memory arrays grow with the corpus: tracemalloc per pass at two corpus lengths.

Usage::

    python benchmarks/profile_train_memory.py CORPUS [--observations 10 20] [--work DIR] [--hierarchy model1]

For each ``--observations`` N the hierarchy (``train_hierarchy``, no speech stage) is trained on the
first N observations of CORPUS in a fresh child process under :mod:`tracemalloc`. At the end of every
pass (shape, subsample, texture, truncate, encode) the child records the pass's peak of traced memory
and the memory still allocated, by the source line that allocated it. The parent then prints, per pass,
the peaks at both lengths and the allocation sites whose live memory grows with the number of frames
(bytes per frame between the two lengths): the whole-corpus per-frame arrays that are held.

tracemalloc sees numpy's arrays but not memory-mapped files (their resident pages count in a process's
RSS too: ``bench_scale.py`` measures that). Results are printed and written as JSON to
``benchmarks/results/train_memory_profile.json`` (``--json`` to choose).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import tracemalloc
from datetime import datetime, timezone
from pathlib import Path

#: how to read the figures (written into the results)
NOTE = ("Below the 800-component cap (a few thousand frames) the texture models' rank still grows with the frame "
        "count: pca.py (components), TextureCoder's float32 bases and the appearance scatter grow with it and "
        "saturate at the cap; they are not per-frame arrays. The per-frame arrays are the sites that grow by a "
        "constant number of bytes per frame in every pass (build.py's node points, pca.py:379 b_x, the poses) in the "
        "shape pass's 'held' figure.")
#: allocation sites below this many bytes at the end of a pass are not recorded
MIN_SITE_BYTES = 64 * 1024


def _rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def child(args: argparse.Namespace) -> None:
    """Train with tracemalloc on; write the per-pass records as JSON to ``args.record``."""
    from hierface.hierarchy import build
    from hierface.hierarchy.spec import load_spec

    records: list[dict] = []
    original = build._PhaseClock.lap

    def lap(self, phase: str) -> None:
        original(self, phase)
        current, peak = tracemalloc.get_traced_memory()
        snap = tracemalloc.take_snapshot().filter_traces([tracemalloc.Filter(False, tracemalloc.__file__)])
        sites = {}
        for stat in snap.statistics("lineno"):
            if stat.size < MIN_SITE_BYTES:
                break
            frame = stat.traceback[0]
            sites[f"{Path(frame.filename).name}:{frame.lineno}"] = stat.size
        records.append({"phase": phase, "peak_traced_mib": peak / 2**20, "live_traced_mib": current / 2**20,
                        "rss_mib": _rss_mib(), "sites": sites})
        tracemalloc.reset_peak()

    build._PhaseClock.lap = lap
    tracemalloc.start(1)
    settings = build.TrainSettings(observations=args.child)
    model = build.train_hierarchy(args.corpus, load_spec(args.hierarchy), args.out, settings=settings, jobs=2)
    Path(args.record).write_text(json.dumps({"observations": args.child, "n_used": model.manifest["n_used"],
                                             "passes": records}))


def growth(a: dict, b: dict) -> dict:
    """Per pass: peaks at both lengths and the allocation sites growing with the frame count (bytes/frame)."""
    frames = b["n_used"] - a["n_used"]
    out = {}
    for pa, pb in zip(a["passes"], b["passes"]):
        sites = {}
        for site in set(pa["sites"]) | set(pb["sites"]):
            d = pb["sites"].get(site, 0) - pa["sites"].get(site, 0)
            if abs(d) / frames >= 8:
                sites[site] = {"bytes_per_frame": round(d / frames, 1),
                               "mib": [round(pa["sites"].get(site, 0) / 2**20, 2),
                                       round(pb["sites"].get(site, 0) / 2**20, 2)]}
        out[pa["phase"]] = {
            "peak_traced_mib": [round(pa["peak_traced_mib"], 1), round(pb["peak_traced_mib"], 1)],
            "live_traced_mib": [round(pa["live_traced_mib"], 1), round(pb["live_traced_mib"], 1)],
            "peak_bytes_per_frame": round((pb["peak_traced_mib"] - pa["peak_traced_mib"]) * 2**20 / frames, 1),
            "live_bytes_per_frame": round((pb["live_traced_mib"] - pa["live_traced_mib"]) * 2**20 / frames, 1),
            "growing_sites": dict(sorted(sites.items(), key=lambda kv: -abs(kv[1]["bytes_per_frame"]))),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("corpus")
    ap.add_argument("--observations", type=int, nargs=2, default=[10, 20], metavar="N")
    ap.add_argument("--hierarchy", default="model1")
    ap.add_argument("--work", help="folder for the models (default: a temporary folder, removed)")
    ap.add_argument("--json")
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    ap.add_argument("--record", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return
    work = Path(args.work or tempfile.mkdtemp(prefix="profile_train_memory_"))
    work.mkdir(parents=True, exist_ok=True)
    runs = []
    try:
        for n in args.observations:
            rec = work / f"obs{n}.json"
            subprocess.run([sys.executable, __file__, args.corpus, "--hierarchy", args.hierarchy, "--child", str(n),
                            "--out", str(work / f"obs{n}"), "--record", str(rec)], check=True)
            runs.append(json.loads(rec.read_text()))
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
        else:
            for n in args.observations:
                shutil.rmtree(work / f"obs{n}", ignore_errors=True)
    from bench_scale import _write, cpu_model, git_commit  # same folder

    result = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "cpu": cpu_model(),
              "commit": git_commit(), "corpus": args.corpus, "hierarchy": args.hierarchy,
              "observations": args.observations, "n_used": [r["n_used"] for r in runs],
              "passes": growth(runs[0], runs[1])}
    for phase, row in result["passes"].items():
        print(f"{phase:10s} peak traced {row['peak_traced_mib'][0]:8.1f} -> {row['peak_traced_mib'][1]:8.1f} MiB "
              f"({row['peak_bytes_per_frame']:+.0f} B/frame), held {row['live_traced_mib'][0]:7.1f} -> "
              f"{row['live_traced_mib'][1]:7.1f} MiB ({row['live_bytes_per_frame']:+.0f} B/frame)")
        for site, g in list(row["growing_sites"].items())[:8]:
            print(f"    {site:32s} {g['bytes_per_frame']:+8.1f} B/frame  ({g['mib'][0]} -> {g['mib'][1]} MiB)")
    result["note"] = NOTE
    result["summary"] = {phase: {"held_bytes_per_frame": row["live_bytes_per_frame"],
                                 "peak_bytes_per_frame": row["peak_bytes_per_frame"]}
                         for phase, row in result["passes"].items()}
    _write("train_memory_profile", result, args.json)


if __name__ == "__main__":
    main()
