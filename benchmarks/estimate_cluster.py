"""Paper estimate of training on a Dask cluster: task durations and sizes measured here, scaled up.

Trains model1 (hierarchy only) on a corpus through Dask's synchronous scheduler with every
texture-pass and encoding-pass task timed (CPU seconds, `time.process_time`) and every partial
model sized, then predicts, for a corpus of ``--hours`` of 25 fps video and W workers, the wall
time of the texture pass (critical path of the fixed merge tree vs total work / W), of the
encoding pass (one task per block of frames), of the serial parts that run in the command's own
process (shape models, subsample, the appearance models, ``c`` and the look-up table keys,
measured per frame here), and the bytes moved between workers. Usage::

    python benchmarks/estimate_cluster.py CORPUS [--hours 10] [--workers 16 64]

Prints a table and writes ``benchmarks/results/estimate_cluster.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def measure(corpus: str, work: Path) -> dict:
    from threadpoolctl import threadpool_limits

    import hierface.cluster.train_tasks as tt
    from hierface.cluster.dask_run import SYNC
    from hierface.hierarchy.build import TrainSettings, train_hierarchy
    from hierface.hierarchy.spec import load_spec

    log = {"chunk": [], "merge": [], "finish": [], "encode": []}
    chunk_task, merge_task, finish_task, encode_task = (tt.texture_chunk_task, tt.merge_task, tt.finish_task,
                                                        tt.encode_block_task)

    def timed_chunk(plan, j):
        t = time.process_time()
        r = chunk_task(plan, j)
        size = sum(sys.getsizeof(m) for m in r["leaves"].values())
        log["chunk"].append({"rows": len(next(iter(r["alpha"].values()))), "cpu_s": time.process_time() - t,
                             "leaf_bytes": size})
        return r

    def timed_merge(a, b, key, *rest):
        t = time.process_time()
        r = merge_task(a, b, key, *rest)
        log["merge"].append({"key": key, "cpu_s": time.process_time() - t, "out_bytes": sys.getsizeof(r[0])})
        return r

    def timed_finish(root, *rest):  # a stream's root as its PCA (the eigendecomposition of a scatter sum)
        t = time.process_time()
        r = finish_task(root, *rest)
        log["finish"].append({"cpu_s": time.process_time() - t})
        return r

    def timed_encode(plan, coders, j, block):
        t = time.process_time()
        r = encode_task(plan, coders, j, block)
        log["encode"].append({"rows": r["n_rows"], "cpu_s": time.process_time() - t,
                              "scatter_bytes": sum(S.nbytes for S in r["scatter"].values())})
        return r

    tt.texture_chunk_task, tt.merge_task, tt.finish_task, tt.encode_block_task = (timed_chunk, timed_merge,
                                                                                 timed_finish, timed_encode)
    try:
        t0 = time.process_time()
        with threadpool_limits(1):
            m = train_hierarchy(corpus, load_spec("model1"), work / "model", settings=TrainSettings(), client=SYNC)
        total = time.process_time() - t0
    finally:
        tt.texture_chunk_task, tt.merge_task, tt.finish_task, tt.encode_block_task = (chunk_task, merge_task,
                                                                                     finish_task, encode_task)
    tasks = sum(x["cpu_s"] for x in log["chunk"] + log["merge"] + log["finish"] + log["encode"])
    tm = m.manifest["timings"]
    fixed = tm["subsample_cpu_s"] + tm["truncate_cpu_s"]  # a fixed number of frames (--subsample), per model
    return {"n_used": m.manifest["n_used"], "timings": tm, "total_cpu_s": total, "task_cpu_s": tasks,
            "serial_cpu_s": total - tasks, "serial_fixed_cpu_s": fixed, **log}


def estimate(meas: dict, *, hours: float, workers: list[int], fps: float = 25.0, chunk: int = 1000) -> dict:
    frames = int(hours * 3600 * fps)
    n_chunks = math.ceil(frames / chunk)
    full = [c for c in meas["chunk"] if c["rows"] == max(x["rows"] for x in meas["chunk"])]
    t_chunk = max(c["cpu_s"] for c in full) * chunk / full[0]["rows"]
    keys = sorted({m["key"] for m in meas["merge"]})
    per_key = {k: max(m["cpu_s"] for m in meas["merge"] if m["key"] == k) for k in keys}
    # a merge above level 1 joins two capped models (up to 800 + 800 components): ~1.6x a level-1 merge
    t_merge_sum = sum(per_key.values())          # one merge of every (node, channel)
    t_merge_max = max(per_key.values())          # the slowest channel's merge
    depth = math.ceil(math.log2(max(n_chunks, 2)))
    work = n_chunks * t_chunk + (n_chunks - 1) * t_merge_sum * 1.3
    critical = t_chunk + depth * t_merge_max * 1.6
    # the encoding pass: one task per block of used frames; their scatters (a few MB) summed on workers
    blocks = [e for e in meas["encode"] if e["rows"] == max(x["rows"] for x in meas["encode"])]
    block_rows = blocks[0]["rows"]
    t_block = max(e["cpu_s"] for e in blocks)
    n_blocks = math.ceil(frames / block_rows)
    encode_work = n_blocks * t_block
    # the streams' roots as PCAs: one task per (node, channel), the same work whatever the corpus length
    finish_work = sum(f["cpu_s"] for f in meas["finish"])
    finish_crit = max(f["cpu_s"] for f in meas["finish"])
    # in the command's own process: a fixed part (subsample, truncation) and a part per frame (shape
    # models, the appearance models' c, the look-up table keys, writing the model)
    serial_per_frame = (meas["serial_cpu_s"] - meas["serial_fixed_cpu_s"]) / meas["n_used"]
    serial = meas["serial_fixed_cpu_s"] + serial_per_frame * frames
    leaf = sum(c["leaf_bytes"] for c in full) / len(full)
    merged = sum(m["out_bytes"] for m in meas["merge"]) / max(1, len(meas["merge"]) // max(1, len(keys)))
    # partial models stay on the worker that made them; Dask runs a merge where one of its inputs is,
    # so at most the other one moves: one partial model per merge
    transfer = (n_chunks - 1) * merged
    # and one block's scatters per node per tree level: a few MB
    transfer += (n_blocks - 1) * max(e["scatter_bytes"] for e in blocks)
    t1 = work + finish_work + encode_work + serial
    rows = {}
    for w in workers:
        texture = max(work / w, critical) + max(finish_work / w, finish_crit)
        encode = max(encode_work / w, t_block)
        wall = texture + encode + serial
        rows[str(w)] = {"texture_pass_s": round(texture), "encode_pass_s": round(encode), "serial_s": round(serial),
                        "wall_s": round(wall), "efficiency": round(t1 / (w * wall), 3),
                        "texture_pass_efficiency": round((work + finish_work) / (w * texture), 3),
                        "transfer_gb_per_s": round(transfer / (texture + encode) / 1e9, 3)}
    return {"hours": hours, "frames": frames, "chunks": n_chunks, "tree_depth": depth,
            "chunk_task_cpu_s": round(t_chunk, 1), "merge_cpu_s_per_channel": {k: round(v, 2) for k, v in per_key.items()},
            "texture_work_cpu_s": round(work), "critical_path_s": round(critical),
            "finish_work_cpu_s": round(finish_work, 1), "finish_critical_s": round(finish_crit, 1),
            "encode_blocks": n_blocks, "encode_block_cpu_s": round(t_block, 2), "encode_work_cpu_s": round(encode_work),
            "serial_fixed_cpu_s": round(meas["serial_fixed_cpu_s"], 1), "serial_cpu_s_per_frame": round(serial_per_frame, 5), "transfer_gb": round(transfer / 1e9, 1),
            "one_process_s": round(t1), "workers": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("corpus")
    ap.add_argument("--hours", type=float, default=10.0)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 16, 64])
    ap.add_argument("--json")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="estimate_cluster_"))
    try:
        meas = measure(args.corpus, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    est = estimate(meas, hours=args.hours, workers=args.workers)
    from bench_scale import cpu_model, git_commit  # same folder

    out = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "cpu": cpu_model(),
           "commit": git_commit(), "corpus": args.corpus, "measured": meas, "estimate": est}
    print(json.dumps(est, indent=1))
    RESULTS.mkdir(exist_ok=True)
    dest = Path(args.json) if args.json else RESULTS / "estimate_cluster.json"
    dest.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {dest}")


if __name__ == "__main__":
    main()
