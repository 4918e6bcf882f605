"""Start-up of ``hierface animate``: loading a model and rendering its first frame, with and without checksums.

Usage::

    .venv/bin/python benchmarks/bench_model_load.py \\
        --model MODEL [--baseline-src OTHER_CHECKOUT/src] [--repeats 7] --json benchmarks/results/model_load.json

(no thread variables: ``hierface animate`` is measured as the README runs it). The baseline checkout
must be able to read MODEL: a checkout from before model format version 2 refuses a model trained
by a newer one, and the run then stops with that error.

Each measurement is a fresh interpreter (as ``hierface animate`` is) that times,
after its imports, ``HierarchicalModel.load``, the speech stage's loading (when
the model has one), the renderer's preparation and the first rendered frame of
a 2-s animation at the model's mean. The model files are read once before the
runs, so every run finds them in the page cache (a cold cache measures the disk).

Compared in the same run, alternating, medians over ``--repeats``:

* ``checked`` — this checkout on a copy of MODEL whose manifest records checksums
  (made in a temporary folder when MODEL has none): every node, LUT and
  speech-stage array is verified and range-checked as ``animate`` does;
* ``unchecked`` — this checkout on the same copy without its checksums (an older
  model: warning, range checks on every array);
* ``baseline`` (with ``--baseline-src``) — another checkout's ``src`` (e.g. a
  ``git worktree`` of main) on the copy without checksums: today's start-up.

The figure of merit is ``checked / baseline`` (goal: <= 1.10).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_visual_speech import _cpu  # noqa: E402

CHILD = r"""
import json, sys, time, logging
logging.disable(logging.WARNING)
import numpy as np
from hierface.hierarchy.model import HierarchicalModel
from hierface.render.renderer import make_renderer, render_frames
t0 = time.perf_counter()
model = HierarchicalModel.load(sys.argv[1])
if "speech" in model.manifest.get("stages", {}):
    from hierface.synthesis.stage import load_speech_stage
    synth = load_speech_stage(model)
    if "hmcm" in synth.synths:
        synth.synths["hmcm"]  # what `animate --speech` reads (the default method)
t1 = time.perf_counter()
renderer = make_renderer(model, fps=50)
tracks = {n: np.zeros((100, model.node_model(n).appearance.n_components)) for n in model.node_names}
frame = next(iter(render_frames(model, tracks, rate=50, fps=50, renderer=renderer)))
t2 = time.perf_counter()
print(json.dumps({"load_s": t1 - t0, "first_frame_s": t2 - t0}))
"""


def _child(model: Path, src: str | None) -> dict:
    """One fresh interpreter loading ``model`` (with ``src`` first on the path); its timings.

    A child that fails ends the benchmark with its last error line (e.g. an older checkout's
    ``--baseline-src`` refusing a model format it cannot read) instead of a traceback of this script.
    """
    env = dict(os.environ)
    if src:
        env["PYTHONPATH"] = src
    out = subprocess.run([sys.executable, "-c", CHILD, str(model)], capture_output=True, text=True, env=env)
    if out.returncode:
        lines = [line for line in out.stderr.splitlines() if line.strip()]
        who = f"the checkout at {src}" if src else "this checkout"
        raise SystemExit(f"loading {model} with {who} failed: {lines[-1] if lines else f'exit {out.returncode}'}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _prepare(model: Path, tmp: Path) -> tuple[Path, Path]:
    """(copy with checksums, copy without): hard links where possible, only the manifests differ."""
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.io.files import write_json

    checked, unchecked = tmp / "checked", tmp / "unchecked"
    for dst in (checked, unchecked):
        shutil.copytree(model, dst, copy_function=os.link if _same_fs(model, tmp) else shutil.copy2)
        (dst / "manifest.json").unlink()
        shutil.copy2(model / "manifest.json", dst / "manifest.json")
    m = HierarchicalModel.load(checked, check_stages=False)
    if "checksums" not in m.manifest:  # an older model: adopt its files as they are
        files = [str(p.relative_to(checked)) for d in ("nodes", "lut", "speech") if (checked / d).is_dir()
                 for p in sorted((checked / d).iterdir()) if p.is_file() and not p.name.startswith(".")]
        m.record_checksums(files)
        write_json(checked / "manifest.json", m.manifest)
    manifest = json.loads((checked / "manifest.json").read_text())
    manifest.pop("checksums", None)
    write_json(unchecked / "manifest.json", manifest)
    return checked, unchecked


def _same_fs(a: Path, b: Path) -> bool:
    return os.stat(a).st_dev == os.stat(b).st_dev


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--baseline-src", help="src/ of another checkout to compare with (e.g. a worktree of main)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    model = Path(args.model)
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_TMP")) as tmp:
        checked, unchecked = _prepare(model, Path(tmp))
        variants = {"checked": (checked, None), "unchecked": (unchecked, None)}
        if args.baseline_src:
            variants["baseline"] = (unchecked, args.baseline_src)
        for path, src in variants.values():  # warm the page cache and numba's
            _child(path, src)
        runs = {k: [] for k in variants}
        for _ in range(args.repeats):
            for k, (path, src) in variants.items():
                runs[k].append(_child(path, src))
    med = {k: {m: statistics.median(r[m] for r in v) for m in ("load_s", "first_frame_s")} for k, v in runs.items()}
    size = sum(p.stat().st_size for p in model.rglob("*") if p.is_file())
    result = {"model": str(model), "model_mb": round(size / 1e6, 1), "repeats": args.repeats, "cpu": _cpu(),
              "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "medians": med, "runs": runs}
    if "baseline" in med:
        result["checked_over_baseline"] = med["checked"]["first_frame_s"] / med["baseline"]["first_frame_s"]
    result["checked_over_unchecked"] = med["checked"]["first_frame_s"] / med["unchecked"]["first_frame_s"]
    print(f"{model} ({result['model_mb']} MB), {result['cpu']}, medians of {args.repeats}:")
    for k, v in med.items():
        print(f"  {k:<10} load {v['load_s']:.3f} s   load + first frame {v['first_frame_s']:.3f} s")
    for k in ("checked_over_baseline", "checked_over_unchecked"):
        if k in result:
            print(f"  {k}: {result[k]:.3f}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
