"""Batch PCA vs chunked eigenspace-addition PCA: time and peak memory.

Plain script: prints a table and writes JSON. Data are synthetic
texture-like vectors (a decaying spectrum of latent modes plus noise),
generated chunk by chunk from fixed seeds so both methods see identical data
and the chunked run never holds the whole matrix.

    .venv/bin/python benchmarks/bench_pca_merge.py \
        --n 5000 --d 20000 --chunk 1000 --out bench_pca_merge.json

The full 5000 x 20000 problem needs ~0.8 GB for the batch data matrix alone
and several minutes on one core; the defaults are a quick smaller case.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
import tracemalloc
from datetime import datetime, timezone

import numpy as np

from hierface.models.pca import PCAModel

from bench_visual_speech import _commit, _cpu  # noqa: E402  (a sibling script: benchmarks/ is on sys.path)


def make_chunk(i: int, rows: int, d: int, n_modes: int, seed: int) -> np.ndarray:
    basis_rng = np.random.default_rng(seed)
    basis = basis_rng.standard_normal((n_modes, d)) / np.sqrt(d)
    scales = 100.0 * np.geomspace(1.0, 1e-2, n_modes)
    rng = np.random.default_rng([seed, i])
    return 128.0 + (rng.standard_normal((rows, n_modes)) * scales) @ basis + rng.standard_normal((rows, d))


def chunks(n: int, d: int, chunk: int, n_modes: int, seed: int):
    for i, start in enumerate(range(0, n, chunk)):
        yield make_chunk(i, min(chunk, n - start), d, n_modes, seed)


def measure(fn):
    tracemalloc.start()
    t0 = time.perf_counter()
    model = fn()
    dt = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return model, dt, peak


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="number of vectors")
    ap.add_argument("--d", type=int, default=4000, help="vector dimension")
    ap.add_argument("--chunk", type=int, default=500, help="chunk size (thesis: 1000)")
    ap.add_argument("--modes", type=int, default=200, help="latent modes in the synthetic data")
    ap.add_argument("--energy", type=float, default=0.98)
    ap.add_argument("--merge-energy", type=float, default=None, help="per-merge truncation (default exact)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="bench_pca_merge.json")
    args = ap.parse_args()

    def batch():
        X = np.vstack(list(chunks(args.n, args.d, args.chunk, args.modes, args.seed)))
        return PCAModel.fit(X, energy=args.energy)

    def chunked():
        return PCAModel.fit_chunks(
            chunks(args.n, args.d, args.chunk, args.modes, args.seed),
            energy=args.energy,
            merge_energy=args.merge_energy,
        )

    mb, tb, pb = measure(batch)
    mc, tc, pc = measure(chunked)
    k = min(mb.n_components, mc.n_components)
    rel = float(np.max(np.abs(mb.eigenvalues_[:k] - mc.eigenvalues_[:k]) / mb.eigenvalues_[:k])) if k else 0.0
    rows = [
        ("batch", tb, pb, mb.n_components),
        ("chunked", tc, pc, mc.n_components),
    ]
    print(f"PCA of {args.n} x {args.d} (chunks of {args.chunk}, energy {args.energy})")
    print(f"{'method':<10}{'time s':>10}{'peak MB':>12}{'k':>8}")
    for name, t, p, kk in rows:
        print(f"{name:<10}{t:>10.2f}{p / 2**20:>12.1f}{kk:>8}")
    print(f"max relative eigenvalue difference over {k} components: {rel:.2e}")
    result = {
        "benchmark": "pca_merge",
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "cpu": _cpu(), "commit": _commit(),
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "python": platform.python_version()},
        "params": vars(args),
        "batch": {"seconds": tb, "peak_bytes": pb, "n_components": mb.n_components},
        "chunked": {"seconds": tc, "peak_bytes": pc, "n_components": mc.n_components},
        "max_rel_eigenvalue_diff": rel,
    }
    with open(args.out, "w", encoding="utf-8") as fh:
        json.dump(result, fh, indent=2)
        fh.write("\n")


if __name__ == "__main__":
    main()
