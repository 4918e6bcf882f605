"""Benchmark `hierface train`: time, peak memory, modes, reconstruction RMS, LUT agreement, load time.

Usage::

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_train.py train CORPUS SPEC OUT [--observations N]
        # one training run in a child process under /usr/bin/time -v; prints wall time and peak RSS
    python benchmarks/bench_train.py evaluate CORPUS MODEL [--frames 200]
        # per-node luminance RMS (0-255) of training frames rebuilt from their own parameters, modes at the
        # model's energy, load time, LUT agreement (b_l keys vs raw matching)
    python benchmarks/bench_train.py merge CORPUS --frames 1500
        # chunked + merged texture PCA vs batch PCA (face and mouth luminance of the first N frames)

Every command prints a table and writes JSON beside OUT/MODEL (``*.bench.json``).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def _train(args: argparse.Namespace) -> None:
    if args.child:
        import logging

        from hierface.hierarchy.build import TrainSettings, train_hierarchy
        from hierface.hierarchy.spec import load_spec

        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
        settings = TrainSettings(observations=args.observations, merge_energy=args.merge_energy,
                                 max_components=args.max_components)
        train_hierarchy(args.corpus, load_spec(args.spec), args.out, settings=settings, jobs=args.jobs)
        return
    import shutil

    shutil.rmtree(args.out, ignore_errors=True)
    cmd = ["/usr/bin/time", "-v", sys.executable, __file__, "train", args.corpus, args.spec, args.out, "--child",
           "--jobs", str(args.jobs), "--merge-energy", str(args.merge_energy)]
    if args.observations:
        cmd += ["--observations", str(args.observations)]
    if args.max_components:
        cmd += ["--max-components", str(args.max_components)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode:
        sys.stderr.write(proc.stderr)
        raise SystemExit(proc.returncode)
    rss_kb = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", proc.stderr).group(1))
    man = json.loads((Path(args.out) / "manifest.json").read_text())
    row = {"spec": args.spec, "observations": args.observations, "n_used": man["n_used"], "wall_s": round(wall, 1),
           "peak_rss_gb": round(rss_kb / 1024**2, 3), "timings": man["timings"],
           "merge_energy": args.merge_energy, "max_components": args.max_components,
           "modes": {n: {k: i[k] for k in ("shape", "grey_level", "appearance", "luminance", "hue", "saturation")}
                     for n, i in man["nodes"].items()},
           "streaming_peak_components": {n: i["streaming_peak_components"] for n, i in man["nodes"].items()}}
    print(json.dumps(row, indent=1))
    Path(args.out + ".bench.json").write_text(json.dumps(row, indent=1))


def _evaluate(args: argparse.Namespace) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from hierface.corpus.store import Corpus
    from hierface.hierarchy.model import HierarchicalModel

    t0 = time.perf_counter()
    m = HierarchicalModel.load(args.model)
    load_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for n in m.node_names:
        m.node_model(n)
    nodes_s = time.perf_counter() - t0
    corpus = Corpus(args.corpus)
    used = np.flatnonzero(m.used)
    pick = np.sort(np.random.default_rng(0).choice(used, min(args.frames, used.size), replace=False))
    sq = {n: [] for n in m.node_names}
    rows_l = {n: {} for n in m.node_names if m.node_info(n)["lut"]}
    pos = 0
    for i, frame in enumerate(corpus.iter_frames(int(pick[0]), int(pick[-1]) + 1), start=int(pick[0])):
        if i != pick[pos]:
            continue
        pos += 1
        for n in m.node_names:
            node, p = m.node_model(n), m.params(n)
            y = node.sample(frame, corpus.landmarks[i])[:, 0]
            _, lum = node.decode(p["c"][i], alpha=p["alpha"][i], beta=p["beta"][i])
            sq[n].append(float(np.mean((lum - y) ** 2)))
            if n in rows_l:
                rows_l[n][i] = y
        if pos == pick.size:
            break
    out = {"model": args.model, "load_s": round(load_s, 3), "all_nodes_s": round(nodes_s, 3), "nodes": {}}
    rng = np.random.default_rng(1)
    for n in m.node_names:
        info = m.node_info(n)
        res = {"rms_0_255": round(255 * float(np.sqrt(np.mean(sq[n]))), 2),
               "modes": {k: info[k] for k in ("shape", "grey_level", "appearance", "luminance", "hue", "saturation")}}
        if n in rows_l:
            lut, node = m.lut(n), m.node_model(n)
            frame_of_row = {int(f): r for r, f in enumerate(lut.frames)}
            L = np.array([rows_l[n][i] for i in pick], dtype=np.float64)
            rows = np.array([frame_of_row[int(i)] for i in pick])
            got = lut.match(L)
            res["lut_training_self_%"] = round(100 * float(np.mean(got == rows)), 1)
            # raw-space matching against the sampled subset of rows vs b_l matching restricted to the same rows
            sub = ColourSubset(lut, rows)
            noisy = L + rng.normal(0, 4 / 255, L.shape)
            c = rng.standard_normal((L.shape[0], node.appearance.n_components)) * node.appearance.std_
            synth = np.array([node.decode(ci)[1] for ci in c])
            for name, Q in (("perturbed", noisy), ("synthesised", synth),
                            ("synthesised_in_subspace", node.luminance.reconstruct(node.luminance.project(synth)))):
                raw = np.argmin(((Q[:, None, :] - L[None, :, :]) ** 2).sum(-1), axis=1)
                res[f"lut_{name}_%"] = round(100 * float(np.mean(sub.match(Q) == raw)), 1)
        out["nodes"][n] = res
    print(json.dumps(out, indent=1))
    Path(args.model + ".eval.json").write_text(json.dumps(out, indent=1))


class ColourSubset:
    """A LUT restricted to some rows (to compare with raw matching over the same rows)."""

    def __init__(self, lut, rows):
        from hierface.hierarchy.lut import ColourLUT

        self.lut = ColourLUT(lut.keys[rows], lut.residual2[rows], lut.frames[rows], lut.values, lut.lo, lut.scale,
                             luminance=lut.luminance)

    def match(self, Q):
        return self.lut.match(Q)


def _merge(args: argparse.Namespace) -> None:
    from hierface.corpus.store import Corpus
    from hierface.hierarchy.build import StreamingPCA
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.models.pca import PCAModel

    m = HierarchicalModel.load(args.model)
    corpus = Corpus(args.corpus)
    out = {}
    for n in args.nodes.split(","):
        node = m.node_model(n)
        Y = np.array([node.sample(f, corpus.landmarks[i])[:, 0]
                      for i, f in enumerate(corpus.iter_frames(0, args.frames)) if m.used[i]], dtype=np.float64)
        t0 = time.perf_counter()
        batch = PCAModel.fit(Y)
        tb = time.perf_counter() - t0
        for me, cap in ((None, None), (0.999, None), (0.99, None), (0.99, args.cap)):
            s = StreamingPCA(merge_energy=me, max_components=cap)
            t0 = time.perf_counter()
            for i in range(0, Y.shape[0], args.chunk):
                s.add(Y[i:i + args.chunk])
            ts = time.perf_counter() - t0
            r = s.result(1.0)
            k98 = batch.n_components_for_energy(0.98)
            kk = min(k98, r.n_components)
            ang = np.degrees(np.arccos(np.clip(np.linalg.svd(r.components_[:10] @ batch.components_[:10].T,
                                                             compute_uv=False), -1, 1)))
            sub = np.linalg.svd(r.components_[:kk] @ batch.components_[:k98].T, compute_uv=False)
            out[f"{n}/merge_energy={me},cap={cap}"] = {
                "n": int(Y.shape[0]), "D": int(Y.shape[1]), "batch_s": round(tb, 2), "stream_s": round(ts, 2),
                "peak_k": s.peak_components, "k98_batch": int(k98), "k98_stream": int(r.n_components_for_energy(0.98)),
                "eig_rel_err_top10_max": float(np.max(np.abs(r.eigenvalues_[:10] / batch.eigenvalues_[:10] - 1))),
                "angle_top10_max_deg": float(ang.max()),
                "k98_subspace_mean_cos2": float(np.sum(sub**2) / k98),
                "energy_held": float(r.explained_energy)}
    print(json.dumps(out, indent=1))
    Path(args.model + ".merge.json").write_text(json.dumps(out, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("corpus")
    t.add_argument("spec")
    t.add_argument("out")
    t.add_argument("--observations", type=int)
    t.add_argument("--jobs", type=int, default=2)
    t.add_argument("--merge-energy", type=float, default=0.99)
    t.add_argument("--max-components", type=int, default=800)
    t.add_argument("--child", action="store_true")
    t.set_defaults(func=_train)
    e = sub.add_parser("evaluate")
    e.add_argument("corpus")
    e.add_argument("model")
    e.add_argument("--frames", type=int, default=200)
    e.set_defaults(func=_evaluate)
    g = sub.add_parser("merge")
    g.add_argument("corpus")
    g.add_argument("model")
    g.add_argument("--frames", type=int, default=1500)
    g.add_argument("--nodes", default="mouth,face")
    g.add_argument("--chunk", type=int, default=500)
    g.add_argument("--cap", type=int, default=100)
    g.set_defaults(func=_merge)
    args = ap.parse_args()
    args.func(args)


if __name__ == "__main__":
    main()
