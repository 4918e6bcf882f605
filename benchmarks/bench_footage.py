"""Your own footage: corpus build + train time and peak memory for 1 minute at 360x288, 720p and 1080p.

The inputs are made at run time (never stored): the 20 GRID s1 ``dev`` clips joined into one
~60-s recording (FFmpeg from ``imageio-ffmpeg``), and copies upscaled to 1280x720 and
1920x1080 at 30 fps. For each size it runs, as a user would::

    hierface -q corpus build REC.mp4 --out CORPUS --jobs 2
    hierface -q train CORPUS --hierarchy model1 --out MODEL --states 40

under ``/usr/bin/time -v`` (wall time, peak RSS of the largest process) and prints a table, the
ratios to the 360x288 run and the 1080p/720p ratio, and writes JSON. Usage::

    .venv/bin/python benchmarks/bench_footage.py [--sizes 360,720,1080] [--json benchmarks/results/footage.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.media_helpers import join_clips  # noqa: E402

DEV = ROOT.parent / "shared" / "data" / "grid_s1" / "dev"
SIZES = {"360": dict(), "720": dict(height=720, width=1280, fps=30), "1080": dict(height=1080, width=1920, fps=30)}


def _cpu() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        return re.search(r"Model name:\s*(.+)", out).group(1).strip()
    except Exception:  # noqa: BLE001 - informational only
        return platform.processor() or "unknown"


def _timed(cmd: list[str]) -> dict:
    """Run ``cmd`` under GNU time, in the environment the user has (the commands set their own thread
    budget, as the README runs them); wall seconds and peak RSS (MiB)."""
    t = time.perf_counter()
    done = subprocess.run(["/usr/bin/time", "-v", *cmd], capture_output=True, text=True)
    wall = time.perf_counter() - t
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stderr[-2000:]}")
    rss = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", done.stderr).group(1))
    return {"seconds": round(wall, 1), "peak_rss_mib": round(rss / 1024, 1)}


def _write(rows: dict, args: argparse.Namespace, *, complete: bool) -> None:
    """Write the JSON of the sizes measured so far (``complete`` False while more sizes are to come)."""
    base = rows.get("360")
    for r in rows.values():
        if base:
            r["time_vs_360"] = round(r["total_s"] / base["total_s"], 2)
    doc = {"benchmark": "footage", "date": time.strftime("%Y-%m-%d"), "cpu": _cpu(),
           "command": "benchmarks/bench_footage.py --sizes " + args.sizes, "complete": complete,
           "sizes_asked": args.sizes.split(","), "rows": rows}
    if "720" in rows and "1080" in rows:
        doc["ratio_1080_vs_720"] = round(rows["1080"]["total_s"] / rows["720"]["total_s"], 2)
        if complete:
            print(f"1080p / 720p total time: {doc['ratio_1080_vs_720']}")
    try:
        doc["commit"] = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                                       text=True).stdout.strip()
    except OSError:
        pass
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
    if complete:
        print(f"wrote {args.json}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", default="360,720,1080", help="comma-separated: 360, 720, 1080")
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "footage.json"))
    args = ap.parse_args()
    unknown = [s for s in args.sizes.split(",") if s not in SIZES]
    if unknown:
        raise SystemExit(f"--sizes: unknown {', '.join(unknown)}; choose from {', '.join(SIZES)}")
    hierface = str(Path(sys.executable).parent / "hierface")
    clips = sorted(DEV.glob("*.mpg"))
    if len(clips) < 2:
        raise SystemExit(f"GRID dev clips not found in {DEV}")
    rows = {}
    with tempfile.TemporaryDirectory(prefix="hierface-footage-") as tmp:
        for size in args.sizes.split(","):
            rec = join_clips(clips, Path(tmp) / f"talk{size}.mp4", **SIZES[size])
            corpus, model = Path(tmp) / f"c{size}", Path(tmp) / f"m{size}"
            build = _timed([hierface, "-q", "corpus", "build", str(rec), "--out", str(corpus), "--jobs", "2"])
            train = _timed([hierface, "-q", "train", str(corpus), "--hierarchy", "model1", "--out", str(model),
                            "--states", "40"])
            info = json.loads(subprocess.run([hierface, "corpus", "info", str(corpus), "--json"], capture_output=True,
                                             text=True, check=True).stdout)
            manifest = json.loads((model / "manifest.json").read_text())
            root = manifest["nodes"]["face"]
            rows[size] = {"frame_size": info["frame_size"], "fps": info["fps"], "n_frames": info["n_frames"],
                          "n_observations": info["n_observations"], "face_pixels": root["n_pixels"],
                          "corpus_build": build, "train": train,
                          "total_s": round(build["seconds"] + train["seconds"], 1),
                          "peak_rss_mib": max(build["peak_rss_mib"], train["peak_rss_mib"])}
            r = rows[size]
            print(f"{size:>5}: {r['frame_size'][0]}x{r['frame_size'][1]} {r['fps']:g} fps, {r['n_frames']} frames, "
                  f"{r['n_observations']} obs, face node {r['face_pixels']} px | build {build['seconds']} s "
                  f"{build['peak_rss_mib']} MiB | train {train['seconds']} s {train['peak_rss_mib']} MiB | "
                  f"total {r['total_s']} s", flush=True)
            _write(rows, args, complete=False)  # a stop in the next size keeps this one
    _write(rows, args, complete=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
