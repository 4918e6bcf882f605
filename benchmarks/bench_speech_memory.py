"""The speech stage's peak memory against corpus length, without training a hierarchy on the long corpus.

Usage::

    python benchmarks/bench_speech_memory.py MODEL CORPUS [CORPUS ...] [--src DIR --label L ...] [--json FILE]

For a trained model (its speech node's per-frame ``c``) and one or more corpora, each run fits the speech
stage exactly as ``hierface train`` does (:func:`hierface.synthesis.stage.node_observations`, then
:meth:`SpeechSynthesiser.fit` with the default methods ``sam, hmcm, regress``) in a fresh process under
``/usr/bin/time -v``, on the corpus's own audio, alignments and observations. On a corpus longer than the
model's, the model's ``c`` rows are repeated over the corpus's frames: the arrays have the shapes a model
trained on that corpus would give (frames, appearance dimensions), so the fit's memory is the one to
expect, but the mouths do not belong to the audio (the fitted synthesisers are not meant to be used).
Training model1's hierarchy on 63 minutes takes over an hour on a loaded 2-core host; this takes minutes.

``--src DIR`` (repeatable, one ``--label`` each) runs the fit with another checkout's ``src`` first on
``PYTHONPATH`` (e.g. the code before a change), alternating with this checkout's, so that both share the
host's load. The peak of each stage is sampled with the progress lines the fit prints. Results are printed
and written as JSON (``--json``; default ``benchmarks/results/speech_stage_memory.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def child(model_dir: str, corpus_dir: str) -> None:
    """Fit the speech stage of ``model_dir``'s speech node on ``corpus_dir`` (``c`` repeated to its length)."""
    import numpy as np

    from hierface.corpus.store import Corpus
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.synthesis.pipeline import SpeechSynthesiser
    from hierface.synthesis.stage import node_observations, speech_node

    model = HierarchicalModel.load(model_dir, check_stages=False)
    node = speech_node(model)
    corpus = Corpus(corpus_dir)
    c = np.asarray(model.params(node)["c"])
    reps = -(-corpus.n_frames // len(c))
    tiled = c if reps == 1 and len(c) == corpus.n_frames else np.concatenate([c] * reps)[:corpus.n_frames]

    class Params:
        """What node_observations reads of a model: the speech node's ``c`` over the corpus's frames."""

        def params(self, name):
            return {"c": tiled}

    def say(message):
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"{message} | peak so far {peak:.0f} MiB", flush=True)

    cpu, wall = time.process_time(), time.perf_counter()
    say(f"speech stage of {node} on {corpus.n_frames} frames ({'c repeated %dx' % reps if reps > 1 else 'own c'})")
    synth = SpeechSynthesiser.fit(node_observations(Params(), corpus, node), node=node, progress=say)
    say(f"fitted {', '.join(synth.methods)}: timings {json.dumps(synth.settings['timings'])}, "
        f"cpu {time.process_time() - cpu:.1f} s, wall {time.perf_counter() - wall:.1f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model")
    ap.add_argument("corpora", nargs="+")
    ap.add_argument("--src", action="append", default=[], help="another checkout's src folder, run first")
    ap.add_argument("--label", action="append", default=[], help="one per --src, then one for this checkout")
    ap.add_argument("--work", help="folder for the logs (default: a temporary folder)")
    ap.add_argument("--json")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.model, args.corpora[0])
        return
    import tempfile

    from bench_scale import git_commit, timed

    codes = [*args.src, None]
    labels = args.label or [f"src{i}" for i in range(len(args.src))] + ["this"]
    if len(labels) != len(codes):
        raise SystemExit("give one --label per --src and one for this checkout")
    work = Path(args.work or tempfile.mkdtemp(prefix="bench_speech_memory_"))
    work.mkdir(parents=True, exist_ok=True)
    runs: dict[str, dict] = {}
    for corpus in args.corpora:
        for label, src in zip(labels, codes):
            env = dict(os.environ)
            if src:
                env["PYTHONPATH"] = os.pathsep.join([str(Path(src).resolve()), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
            tag = f"{label}_{Path(corpus).name}"
            row = timed([sys.executable, str(Path(__file__).resolve()), "--child", args.model, corpus],
                        env={k: v for k, v in env.items() if k == "PYTHONPATH"} if src else None,
                        log=work / f"{tag}.log")
            row["n_frames"] = json.loads((Path(corpus) / "manifest.json").read_text())["n_frames"]
            row.pop("rss_timeline", None)
            runs[tag] = row
            print(tag, json.dumps(row), flush=True)
    res = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "host": platform.node(),
           "cpu": next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                        if ln.startswith("model name")), platform.processor()),
           "cores": os.cpu_count(), "load_avg_at_end": list(os.getloadavg()), "commit": git_commit(),
           "model": args.model, "corpora": args.corpora, "codes": dict(zip(labels, [str(c) for c in codes])),
           "runs": runs}
    out = Path(args.json) if args.json else HERE / "results" / "speech_stage_memory.json"
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
