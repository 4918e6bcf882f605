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

__all__ = ["texture_pass_on_cluster", "texture_chunk_task", "chunk_leaf", "chunk_summary", "merge_task", "finish_task",
           "encode_pass_on_cluster", "encode_block_task", "block_scatters", "block_summary", "add_scatters"]

log = logging.getLogger(__name__)

PLAN_FILE = "plan.json"
PLAN_ARRAYS = "plan.npz"


def write_plan(work: Path, *, corpus_root: str, spec, states: dict, used_idx: np.ndarray, settings, children,
               chunk: int, extra: dict | None = None) -> Path:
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
        **(extra or {}),
    })
    return work / PLAN_FILE


def _load_plan(plan_path: str):
    """The plan's corpus and nodes, built once per worker process (per plan file and version)."""
    return _load_plan_cached(plan_path, Path(plan_path).stat().st_mtime_ns)


@lru_cache(maxsize=2)
def _load_plan_cached(plan_path: str, _mtime_ns: int):
    """The plan's corpus, nodes (spec, warp, sampler; points are computed per task from the landmarks)."""
    from hierface.corpus.store import Corpus
    from hierface.hierarchy.model import spec_from_dict
    from hierface.hierarchy.node import TextureSampler
    from hierface.models.warp import PiecewiseAffineWarp

    plan = read_json(plan_path)
    arrays = read_npz(Path(plan_path).with_name(PLAN_ARRAYS))
    corpus = Corpus(plan["corpus"])
    spec = spec_from_dict(plan["spec"])
    used_idx = arrays["used_idx"]
    nodes = {}
    for node in spec.top_down():
        warp = PiecewiseAffineWarp.from_shape(arrays[f"{node.name}.mean_shape"], margin=plan["margin"])
        nodes[node.name] = {"spec": node, "warp": warp,
                            "sampler": TextureSampler(warp), "norm_mean": arrays[f"{node.name}.norm_mean"]}
        if node.name in plan["children"]:
            nodes[node.name]["lut"] = (arrays[f"{node.name}.lut_lo"], arrays[f"{node.name}.lut_scale"])
    return plan, corpus, used_idx, nodes


def _sampled_textures(corpus, used_idx: np.ndarray, nodes: dict, rows: np.ndarray) -> dict[str, np.ndarray]:
    """Every node's YIQ textures (``(rows, pixels, 3)`` float32) of used frames ``rows``, decoded here."""
    from hierface.hierarchy.build import ShapeRows, _iter_used

    shapes = ShapeRows(corpus.landmarks, used_idx)
    points = {name: shapes.node_points(nd["spec"], rows).astype(np.float32) for name, nd in nodes.items()}
    bufs = {name: np.empty((rows.size, nd["warp"].n_pixels, 3), dtype=np.float32) for name, nd in nodes.items()}
    for k, (_row, _i, frame) in enumerate(_iter_used(corpus, used_idx, rows)):
        f = np.ascontiguousarray(frame)  # uint8 sampled as is (the same values as frame_to_float's)
        for name, nd in nodes.items():
            bufs[name][k] = nd["sampler"].sample(f, points[name][k])
    return bufs


def texture_chunk_task(plan_path: str, j: int) -> dict:
    """Chunk ``j`` of the texture pass on a worker (see the module docstring). Returns small results only."""
    from hierface.hierarchy.build import CHANNELS, channel_data, exact_channel, leaf_model, partial_components
    from hierface.hierarchy.lut import LUTValueWriter

    plan, corpus, used_idx, nodes = _load_plan(str(plan_path))
    cs = plan["chunk"]
    rows = np.arange(j * cs, min((j + 1) * cs, used_idx.size))
    bufs = _sampled_textures(corpus, used_idx, nodes, rows)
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
        done = compute(client, summaries + roots, progress=progress, label="textures")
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


# ---------------------------------------------------------------------------------------------------
# pass 4, the encoding pass: per block of used frames a task samples, encodes and writes its rows


def encode_block_task(plan_path: str, coders: dict, j: int, block: int) -> dict:
    """Block ``j`` (``block`` used frames) of the encoding pass on a worker.

    Decodes the block's frames itself, samples every node's texture, encodes it with the node's
    :class:`~hierface.hierarchy.build.TextureCoder` in runs of the single-process pass's
    ``_ENCODE_ROWS`` rows (the same runs, so the same float32 products), writes the weights into the
    model's (shared) parameter files and returns the block's appearance scatter per node and, for nodes
    with a look-up table, each frame's residual and colour score.
    """
    from hierface.hierarchy.build import _ENCODE_ROWS, ENCODED_KINDS
    from hierface.io.rowfile import NpyRowWriter

    plan, corpus, used_idx, nodes = _load_plan(str(plan_path))
    enc_plan = plan["encode"]
    rows = np.arange(j * block, min((j + 1) * block, used_idx.size))
    bufs = _sampled_textures(corpus, used_idx, nodes, rows)
    out: dict = {"j": int(j), "first_row": int(rows[0]), "n_rows": int(rows.size), "scatter": {}, "res2": {},
                 "colour_z": {}}
    for name, coder in coders.items():
        b_x = np.load(enc_plan["b_x"][name], mmap_mode="r")
        writers = {kind: NpyRowWriter(path, tuple(shape), enc_plan["dtype"], create=False)
                   for kind, (path, shape) in enc_plan["weights"][name].items()}
        try:
            S, res2, colour_z = None, [], []
            for a in range(0, rows.size, _ENCODE_ROWS):
                sub = rows[a:a + _ENCODE_ROWS]
                weights, scatter, r2, cz = coder.encode(bufs[name][a:a + sub.size], np.asarray(b_x[sub]))
                for kind in ENCODED_KINDS:
                    writers[kind].write_row_indices(used_idx[sub], weights[kind])
                S = scatter if S is None else S + scatter
                if r2 is not None:
                    res2.append(r2)
                    colour_z.append(cz)
        finally:
            for w in writers.values():
                w.detach()
        out["scatter"][name] = S
        if res2:
            out["res2"][name], out["colour_z"][name] = np.concatenate(res2), np.concatenate(colour_z)
    return out


def block_scatters(block: dict) -> dict:
    """``{node: scatter}`` of an encoding task's result."""
    return block["scatter"]


def block_summary(block: dict) -> dict:
    """An encoding task's result without its scatters (rows, residuals, colour scores)."""
    return {k: v for k, v in block.items() if k != "scatter"}


def add_scatters(a: dict, b: dict) -> dict:
    """Per node, the sum of two blocks' appearance scatters."""
    return {name: a[name] + b[name] for name in a}


def encode_pass_on_cluster(client, corpus, spec, states: dict, enc: dict, used_idx: np.ndarray, settings,
                           out: Path, cs: int, *, progress: bool) -> None:
    """Pass 4 on a Dask cluster: every used frame's texture weights written to ``enc``'s parameter files,
    and each node's appearance scatter (summed along the fixed tree of
    :func:`~hierface.cluster.tree.merge_plan`), residuals and colour scores folded into ``enc[node]``.

    ``enc`` maps node names to the single-process pass's ``_NodeEncoding`` objects; what they then do
    (the appearance model, ``c``, the look-up table keys) runs in this process as without a cluster.
    """
    import shutil

    from dask import delayed

    from hierface.cluster.dask_run import SYNC, compute
    from hierface.hierarchy.build import _ENCODE_ROWS, SHAPE_BLOCK, SPILL_DIR
    from hierface.hierarchy.model import PARAMS_DTYPE
    from hierface.io.rowfile import NpyRowWriter

    n_used = used_idx.size
    block = _ENCODE_ROWS * max(1, cs // _ENCODE_ROWS)
    n_blocks = -(-n_used // block)
    work = out / SPILL_DIR
    work.mkdir(parents=True, exist_ok=True)
    try:
        b_x_files = {}
        for name, st in states.items():  # float64 shape parameters for the tasks, written block by block
            w = NpyRowWriter(work / f"{name}.b_x.npy", (n_used, st.pdm.n_components), np.float64)
            try:
                for rows in st.shapes.blocks(SHAPE_BLOCK):
                    w.write_rows(rows.start, st.shape_params(rows)[0])
            except BaseException:
                w.abort()
                raise
            b_x_files[name] = str(w.close())
        encode = {"b_x": b_x_files, "dtype": np.dtype(PARAMS_DTYPE).str,
                  "weights": {name: e.open_weight_files() for name, e in enc.items()}}
        plan = write_plan(work, corpus_root=str(Path(corpus.root).resolve()), spec=spec, states=states,
                          used_idx=used_idx, settings=settings, children=[], chunk=block, extra={"encode": encode})
        coders = {name: e.coder for name, e in enc.items()}
        if client != SYNC:
            coders = client.scatter([coders], broadcast=True)[0]
        blocks = [delayed(encode_block_task, pure=False)(str(plan), coders, j, block,
                                                         dask_key_name=f"hierface-encode-{j}")
                  for j in range(n_blocks)]
        summaries = [delayed(block_summary)(b, dask_key_name=f"hierface-encoded-{j}") for j, b in enumerate(blocks)]
        items: dict = {j: delayed(block_scatters)(b, dask_key_name=f"hierface-scatter-{j}")
                       for j, b in enumerate(blocks)}
        for m in merge_plan(n_blocks):
            items[m.out] = delayed(add_scatters)(items.pop(m.left), items.pop(m.right),
                                                 dask_key_name=f"hierface-scatter-{m.out}")
        (root,) = items.values()
        done = compute(client, summaries + [root], progress=progress, label="encoding")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    for name, e in enc.items():
        e.add_scatter(done[-1][name])
    for summary in done[:-1]:
        for name, res2 in summary["res2"].items():
            enc[name].put_rows(summary["first_row"], res2, summary["colour_z"][name])
