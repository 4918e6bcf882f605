"""The texture pass of training (pass 3) as Dask tasks: chunk PCAs on workers, merged along the fixed tree.

* :func:`texture_chunk_task` ``(plan, j)``: decodes the frames of chunk ``j`` itself, samples
  every node's texture, writes the look-up tables' rows of those frames into the (shared) table
  files and models the four channels of every node (:func:`~hierface.hierarchy.build.chunk_pca`).
  Nodes of at most :data:`~hierface.models.scatter.EXACT_MAX_DIM` pixels give scatter sums instead
  of chunk PCAs (:func:`~hierface.hierarchy.build.exact_channel`), as in a single process. It
  returns the chunk models (``leaves``), the chunk's photometric ``alpha, beta`` and counts.
* :func:`chunk_leaf` ``(chunk, key)``: one (node, channel)'s chunk model with its component count,
  so a merge depends on that model alone and only it travels between workers;
  :func:`chunk_summary` the small rest of the chunk's result, for the client.
* :func:`merge_task` ``(a, b)``: two partial models -> their eigenspace addition (or the sum of two
  scatter sums), with the largest component count seen so far below it.
* :func:`finish_task`: a stream's root as its final PCA.

The partial models stay in the workers' memory and go from worker to worker as Dask data
(Dask places a merge where one of its inputs is, and spills to the worker's local disk when its
memory fills). Writing each to the shared file system and reading it back cost about a fifth of the
workers' CPU on 9 minutes of GRID s1 (a face-sized partial model is 65 MB). The client submits one
chunk task per chunk and, per (node, channel), the merges of
:func:`~hierface.cluster.tree.merge_plan` - the tree :class:`~hierface.hierarchy.build.StreamingPCA`
uses in a single process, so both give the same model whatever order tasks finish in. Only the
chunk summaries and the final models come back to the client. The corpus, its source videos and
the model directory (the plan and the look-up tables) must be on a file system every worker sees.
"""

from __future__ import annotations

import logging
from functools import lru_cache
from pathlib import Path

import numpy as np

from hierface.cluster.tree import merge_plan
from hierface.io.files import read_json, read_npz, write_json, write_npz

__all__ = ["texture_pass_on_cluster", "texture_chunk_task", "chunk_leaf", "chunk_summary", "merge_task", "finish_task"]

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
    from hierface.hierarchy.build import CHANNELS, _iter_used, channel_data, exact_channel, leaf_model, partial_components
    from hierface.hierarchy.lut import LUTValueWriter

    plan, corpus, used_idx, nodes = _load_plan(str(plan_path))
    cs = plan["chunk"]
    rows = np.arange(j * cs, min((j + 1) * cs, used_idx.size))
    bufs = {name: np.empty((rows.size, nd["warp"].n_pixels, 3), dtype=np.float32) for name, nd in nodes.items()}
    for k, (row, _i, frame) in enumerate(_iter_used(corpus, used_idx, rows)):
        f = np.ascontiguousarray(frame)  # uint8 sampled as is (the same values as frame_to_float's)
        for name, nd in nodes.items():
            bufs[name][k] = nd["sampler"].sample(f, nd["points"][row])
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
            result["leaves"][key] = part
            result["peak"][key] = partial_components(part)
    return result


def chunk_leaf(chunk: dict, key: str) -> tuple:
    """``(model, components)``: the chunk model of stream ``key`` (``"node.channel"``) from a chunk task's result."""
    return chunk["leaves"][key], chunk["peak"][key]


def chunk_summary(chunk: dict) -> dict:
    """A chunk task's result without its models (a few KB: rows, ``alpha``/``beta``, clipped counts, sizes)."""
    return {k: v for k, v in chunk.items() if k != "leaves"}


def merge_task(a: tuple, b: tuple, key: str, merge_energy: float | None, max_components: int | None) -> tuple:
    """Merge two partial models of stream ``key`` (``"node.channel"``, for the dashboard and for timing).

    ``a`` and ``b`` are ``(model, peak)`` pairs (from :func:`chunk_leaf` or an earlier merge), ``peak``
    the most components a model below held. Returns ``(merged, peak)`` (a scatter sum counts 0
    components until it is decomposed).
    """
    from hierface.hierarchy.build import merge_partials, partial_components

    m = merge_partials(a[0], b[0], merge_energy=merge_energy, max_components=max_components)
    return m, max(a[1], b[1], partial_components(m))


def finish_task(root: tuple, merge_energy: float | None, max_components: int | None) -> tuple:
    """``(final PCA, peak components)`` of a stream from its root ``(model, peak)``."""
    from hierface.hierarchy.build import finish_partial

    final = finish_partial(root[0], merge_energy=merge_energy, max_components=max_components)
    return final, max(root[1], final.n_components)


def texture_pass_on_cluster(client, corpus, spec, states: dict, used_idx: np.ndarray, settings, out: Path,
                            children: list[str], cs: int, *, progress: bool):
    """Pass 3 on a Dask cluster; the same return value as the single-process pass (final models, peak sizes)."""
    from dask import delayed

    from hierface.cluster.dask_run import compute
    from hierface.hierarchy.build import CHANNELS, SPILL_DIR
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
        summaries = [delayed(chunk_summary)(c, dask_key_name=f"hierface-summary-{j}")
                     for j, c in enumerate(chunks)]
        keys = [f"{name}.{ch}" for name in states for ch in CHANNELS]
        roots = []
        for key in keys:
            items: dict = {j: delayed(chunk_leaf)(c, key, dask_key_name=f"hierface-leaf-{key}-{j}")
                           for j, c in enumerate(chunks)}
            for m in merge_plan(n_chunks):
                items[m.out] = delayed(merge_task)(
                    items.pop(m.left), items.pop(m.right), key, settings.merge_energy, settings.max_components,
                    dask_key_name=f"hierface-merge-{key}-{m.out}")
            (root,) = items.values()
            roots.append(delayed(finish_task)(root, settings.merge_energy, settings.max_components,
                                                         dask_key_name=f"hierface-final-{key}"))
        done = compute(client, summaries + roots, progress=progress)
        results, finished = done[:n_chunks], dict(zip(keys, done[n_chunks:]))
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
        finals[name] = {ch: finished[f"{name}.{ch}"][0] for ch in CHANNELS}
        peaks[name] = {ch: finished[f"{name}.{ch}"][1] for ch in CHANNELS}
    return finals, peaks
