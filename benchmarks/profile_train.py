"""Where training's time goes, and the streamed texture PCA alone.

    python benchmarks/profile_train.py profile CORPUS --observations 27
        # cProfile of train_hierarchy (model1, one thread, one BLAS thread) on the first N observations;
        # prints the top functions by own and cumulative time
    python benchmarks/profile_train.py stream CORPUS --frames 4000 [--node face]
        # the node's shape-free luminance of the first N frames, streamed through StreamingPCA in chunks
        # of 1000 (defaults: merge energy 0.99, cap 800), timed per chunk; run it with two checkouts'
        # interpreters to compare merges (eigenvalues and leading components saved beside --out)

Both write JSON to benchmarks/results/ (``--json`` to choose).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"


def cmd_profile(args: argparse.Namespace) -> None:
    from threadpoolctl import threadpool_limits

    from hierface.hierarchy.build import TrainSettings, train_hierarchy
    from hierface.hierarchy.spec import load_spec

    out = Path(tempfile.mkdtemp(prefix="profile_train_"))
    prof = cProfile.Profile()
    try:
        with threadpool_limits(1):
            prof.runcall(train_hierarchy, args.corpus, load_spec("model1"), out / "model",
                         settings=TrainSettings(observations=args.observations), jobs=1)
    finally:
        shutil.rmtree(out, ignore_errors=True)
    st = pstats.Stats(prof)
    total = st.total_tt
    rows = sorted(((f"{Path(f).name}:{line}({fn})", tt, ct) for (f, line, fn), (_cc, _nc, tt, ct, _c) in st.stats.items()),
                  key=lambda r: -r[2])[:args.top]
    res = {"corpus": args.corpus, "observations": args.observations, "total_s": round(total, 1),
           "top_cumulative": [{"function": f, "own_s": round(tt, 1), "cumulative_s": round(ct, 1),
                               "share": round(ct / total, 3)} for f, tt, ct in rows]}
    for r in res["top_cumulative"]:
        print(f"{r['cumulative_s']:>9.1f} s {100 * r['share']:5.1f} %  own {r['own_s']:>8.1f} s  {r['function']}")
    _write("profile_train", res, args.json)


def cmd_stream(args: argparse.Namespace) -> None:
    from threadpoolctl import threadpool_limits

    from hierface.corpus.store import Corpus
    from hierface.hierarchy.build import StreamingPCA
    from hierface.hierarchy.node import TextureSampler, frame_to_float
    from hierface.hierarchy.spec import load_spec
    from hierface.models.pdm import PointDistributionModel
    from hierface.models.warp import PiecewiseAffineWarp

    corpus = Corpus(args.corpus)
    node = load_spec("model1").node(args.node)
    pts = node.points(corpus.landmarks[:args.frames].astype(np.float64))
    pdm = PointDistributionModel(scale=node.scale_alignment, energy=0.98).fit(pts)
    sampler = TextureSampler(PiecewiseAffineWarp.from_shape(pdm.mean_shape_, margin=3))
    Y = np.array([sampler.sample(frame_to_float(f), pts[i])[:, 0]
                  for i, f in enumerate(corpus.iter_frames(0, args.frames))], dtype=np.float64)
    times = []
    with threadpool_limits(1):
        s = StreamingPCA(merge_energy=0.99, max_components=800)
        for i in range(0, Y.shape[0], 1000):
            t = time.perf_counter()
            s.add(Y[i:i + 1000])
            times.append(round(time.perf_counter() - t, 2))
        t = time.perf_counter()
        r = s.result(0.98)
        times.append(round(time.perf_counter() - t, 2))
    res = {"corpus": args.corpus, "node": args.node, "frames": args.frames, "D": int(Y.shape[1]),
           "seconds_per_add": times, "total_s": round(sum(times), 1), "k98": r.n_components,
           "peak_components": s.peak_components}
    print(json.dumps(res, indent=1))
    if args.out:
        np.save(args.out + ".components.npy", r.components_[:50])
        np.save(args.out + ".eigenvalues.npy", r.eigenvalues_)
    _write(f"stream_pca_{args.node}", res, args.json)


def _write(name: str, res: dict, path: str | None) -> None:
    from bench_scale import cpu_model, git_commit  # same folder
    from datetime import datetime, timezone

    res = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "cpu": cpu_model(),
           "commit": git_commit(), **res}
    RESULTS.mkdir(exist_ok=True)
    dest = Path(path) if path else RESULTS / f"{name}.json"
    dest.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {dest}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("profile")
    p.add_argument("corpus")
    p.add_argument("--observations", type=int, default=27)
    p.add_argument("--top", type=int, default=30)
    p.add_argument("--json")
    p.set_defaults(func=cmd_profile)
    s = sub.add_parser("stream")
    s.add_argument("corpus")
    s.add_argument("--frames", type=int, default=4000)
    s.add_argument("--node", default="face")
    s.add_argument("--out", help="prefix for the final model's eigenvalues and leading components (.npy)")
    s.add_argument("--json")
    s.set_defaults(func=cmd_stream)
    args = ap.parse_args()
    args.func(args)


if __name__ == "__main__":
    main()
