"""The texture pass of training (pass 3) as Dask tasks: chunk PCAs on workers, merged along the fixed tree.

Tasks are functions of paths and small results:

* :func:`texture_chunk_task` ``(plan, j)``: decodes the frames of chunk ``j`` itself, samples
  every node's texture, writes the look-up tables' rows of those frames into the (shared) table
  files, models the four channels of every node (:func:`~hierface.hierarchy.build.chunk_pca`) and
  writes each chunk model to ``MODEL/.stream/``; returns the file names, the chunk's photometric
  ``alpha, beta`` (a few KB) and counts. Nodes of at most
  :data:`~hierface.models.scatter.EXACT_MAX_DIM` pixels give scatter sums instead of chunk PCAs
  (:func:`~hierface.hierarchy.build.exact_channel`), as in a single process.
* :func:`merge_task` ``(a, b, out)``: two partial-model files -> their eigenspace addition (or the sum
  of two scatter sums) in ``out``.

The client submits one chunk task per chunk and, per (node, channel), the merges of
:func:`~hierface.cluster.tree.merge_plan` - the tree :class:`~hierface.hierarchy.build.StreamingPCA`
uses in a single process, so both give the same model whatever order tasks finish in. The model
directory must be on a file system every worker sees.
"""

from __future__ import annotations

import logging
from functools import lru_cache
from pathlib import Path

import numpy as np

from hierface.cluster.tree import merge_plan
from hierface.io.files import read_json, read_npz, write_json, write_npz

__all__ = ["texture_pass_on_cluster", "texture_chunk_task", "merge_task"]

log = logging.getLogger(__name__)

PLAN_FILE = "plan.json"
PLAN_ARRAYS = "plan.npz"


def write_plan(work: Path, *, corpus_root: str, spec, states: dict, used_idx: np.ndarray, settings, children,
               chunk: int) -> Path:
    """Everything a chunk task needs, as a JSON file and an array file in ``work``."""
    from hierface.hierarchy.model import LUT_DIR

    arrays = {"used_idx": np.asarray(used_idx, dtype=np.int64)}
    for name, st in states.items():
        arrays[f"{name}.mean_shape"] = st.pdm.mean_shape_
        arrays[f"{name}.norm_mean"] = st.norm_mean
        if name in children:
            arrays[f"{name}.lut_lo"], arrays[f"{name}.lut_scale"] = st.lut_range
    write_npz(work / PLAN_ARRAYS, arrays, compress=False)
    out = work.parent
    write_json(work / PLAN_FILE, {
        "corpus": str(corpus_root), "spec": spec.to_dict(), "chunk": int(chunk), "margin": int(settings.margin),
        "merge_energy": settings.merge_energy, "max_components": settings.max_components,
        "children": list(children), "work": str(work),
        "lut_files": {name: str(out / LUT_DIR / f"{name}.values.npy") for name in children},
    })
    return work / PLAN_FILE


def _load_plan(plan_path: str):
    """The plan's corpus and nodes, built once per worker process (per plan file and version)."""
    return _load_plan_cached(plan_path, Path(plan_path).stat().st_mtime_ns)


@lru_cache(maxsize=2)
def _load_plan_cached(plan_path: str, _mtime_ns: int):
    """The plan's corpus, nodes (points of used frames, warp, sampler)."""
    from hierface.corpus.store import Corpus
    from hierface.hierarchy.model import spec_from_dict
    from hierface.hierarchy.node import TextureSampler
    from hierface.models.warp import PiecewiseAffineWarp

    plan = read_json(plan_path)
    arrays = read_npz(Path(plan_path).with_name(PLAN_ARRAYS))
    corpus = Corpus(plan["corpus"])
    spec = spec_from_dict(plan["spec"])
    used_idx = arrays["used_idx"]
    lm = corpus.landmarks.astype(np.float64)[used_idx]
    nodes = {}
    for node in spec.top_down():
        warp = PiecewiseAffineWarp.from_shape(arrays[f"{node.name}.mean_shape"], margin=plan["margin"])
        nodes[node.name] = {"points": node.points(lm).astype(np.float32), "warp": warp,
                            "sampler": TextureSampler(warp), "norm_mean": arrays[f"{node.name}.norm_mean"]}
        if node.name in plan["children"]:
            nodes[node.name]["lut"] = (arrays[f"{node.name}.lut_lo"], arrays[f"{node.name}.lut_scale"])
    return plan, corpus, used_idx, nodes


def texture_chunk_task(plan_path: str, j: int) -> dict:
    """Chunk ``j`` of the texture pass on a worker (see the module docstring). Returns small results only."""
    from hierface.hierarchy.build import (CHANNELS, _iter_used, channel_data, exact_channel, leaf_model,
                                          partial_components, save_partial)
    from hierface.hierarchy.lut import LUTValueWriter

    plan, corpus, used_idx, nodes = _load_plan(str(plan_path))
    cs = plan["chunk"]
    rows = np.arange(j * cs, min((j + 1) * cs, used_idx.size))
    bufs = {name: np.empty((rows.size, nd["warp"].n_pixels, 3), dtype=np.float32) for name, nd in nodes.items()}
    for k, (row, _i, frame) in enumerate(_iter_used(corpus, used_idx, rows)):
        f = np.ascontiguousarray(frame)  # uint8 sampled as is (the same values as frame_to_float's)
        for name, nd in nodes.items():
            bufs[name][k] = nd["sampler"].sample(f, nd["points"][row])
    work = Path(plan["work"])
    result: dict = {"j": int(j), "first_row": int(rows[0]), "leaves": {}, "alpha": {}, "beta": {}, "clipped": {},
                    "peak": {}}
    for name, nd in nodes.items():
        B = bufs[name]
        if name in plan["children"]:
            lo, sc = nd["lut"]
            w = LUTValueWriter(plan["lut_files"][name], used_idx.size, nd["warp"].n_pixels, lo, sc, create=False)
            w.write_block(int(rows[0]), B[:, :, 1:])
            w.detach()
            result["clipped"][name] = w.clipped
        for ch in CHANNELS:
            X, a, b = channel_data(B, ch, nd["norm_mean"])
            if a is not None:
                result["alpha"][name], result["beta"][name] = a, b
            part = leaf_model(X, exact=exact_channel(nd["warp"].n_pixels), merge_energy=plan["merge_energy"],
                              max_components=plan["max_components"])
            key = f"{name}.{ch}"
            result["leaves"][key] = str(save_partial(work / f"{key}.leaf{j}.npz", part))
            result["peak"][key] = partial_components(part)
    return result


def merge_task(a: "tuple[str, int] | dict", b: "tuple[str, int] | dict", key: str, out: str,
               merge_energy: float | None, max_components: int | None) -> tuple[str, int]:
    """Merge two partial models into the file ``out``.

    ``a`` and ``b`` are earlier results: a chunk task's (the leaf file under ``leaves[key]``) or a
    merge task's ``(file, components)``.

    Returns ``(out, components)`` (0 components for a scatter sum); the two input files are deleted.
    """
    from hierface.hierarchy.build import load_partial, merge_partials, partial_components, save_partial

    pa = a["leaves"][key] if isinstance(a, dict) else a[0]
    pb = b["leaves"][key] if isinstance(b, dict) else b[0]
    m = merge_partials(load_partial(pa), load_partial(pb), merge_energy=merge_energy, max_components=max_components)
    save_partial(out, m)
    for p in (pa, pb):
        Path(p).unlink(missing_ok=True)
    return out, partial_components(m)


def texture_pass_on_cluster(client, corpus, spec, states: dict, used_idx: np.ndarray, settings, out: Path,
                            children: list[str], cs: int, *, progress: bool):
    """Pass 3 on a Dask cluster; the same return value as the single-process pass (final models, peak sizes)."""
    from dask import delayed

    from hierface.cluster.dask_run import compute
    from hierface.hierarchy.build import CHANNELS, SPILL_DIR, finish_partial, load_partial
    from hierface.hierarchy.lut import LUTValueWriter
    from hierface.hierarchy.model import LUT_DIR

    n_used = used_idx.size
    n_chunks = -(-n_used // cs)
    work = out / SPILL_DIR
    work.mkdir(parents=True, exist_ok=True)
    lut_writers = {}
    for name in children:
        lo, sc = states[name].lut_range
        lut_writers[name] = LUTValueWriter(out / LUT_DIR / f"{name}.values.npy", n_used, states[name].warp.n_pixels,
                                           lo, sc)
    try:
        plan = str(write_plan(work, corpus_root=str(Path(corpus.root).resolve()), spec=spec, states=states,
                              used_idx=used_idx, settings=settings, children=children, chunk=cs))
        chunks = [delayed(texture_chunk_task, pure=False)(plan, j, dask_key_name=f"hierface-textures-{j}")
                  for j in range(n_chunks)]
        merges: dict[str, list] = {}
        for name in states:
            for ch in CHANNELS:
                key = f"{name}.{ch}"
                items: dict = dict(enumerate(chunks))
                for m in merge_plan(n_chunks):
                    items[m.out] = delayed(merge_task, pure=False)(
                        items.pop(m.left), items.pop(m.right), key, str(work / f"{key}.node{m.out}.npz"),
                        settings.merge_energy, settings.max_components, dask_key_name=f"hierface-merge-{key}-{m.out}")
                    merges.setdefault(key, []).append(items[m.out])
        keys = list(merges)
        done = compute(client, chunks + [t for k in keys for t in merges[k]], progress=progress)
        results, rest = done[:n_chunks], done[n_chunks:]
        merged = {}
        for k in keys:  # {key: [(file, components), ...]}, the root last
            merged[k], rest = rest[:len(merges[k])], rest[len(merges[k]):]
    except BaseException:
        for w in lut_writers.values():
            w.abort()
        raise
    for name, w in lut_writers.items():
        w.close()
        clipped = sum(r["clipped"].get(name, 0) for r in results)
        if clipped:
            log.info("node %s: %d I/Q values clipped to the look-up table's range", name, clipped)
    for name, st in states.items():
        st.alpha, st.beta = np.empty(n_used), np.empty(n_used)
        for r in results:
            sl = slice(r["first_row"], r["first_row"] + len(r["alpha"][name]))
            st.alpha[sl], st.beta[sl] = r["alpha"][name], r["beta"][name]
    finals, peaks = {}, {}
    for name in states:
        finals[name], peaks[name] = {}, {}
        for ch in CHANNELS:
            key = f"{name}.{ch}"
            done = merged.get(key, [])
            final = finish_partial(load_partial(done[-1][0] if done else results[0]["leaves"][key]),
                                   merge_energy=settings.merge_energy, max_components=settings.max_components)
            finals[name][ch] = final
            peaks[name][ch] = max([r["peak"][key] for r in results] + [k for _, k in done] + [final.n_components])
    return finals, peaks
