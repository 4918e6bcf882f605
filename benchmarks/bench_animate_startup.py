"""Where `hierface animate`'s start-up goes: CPU seconds of each phase, in fresh processes.

Usage::

    .venv/bin/python benchmarks/bench_animate_startup.py --model bench_work/m1 \\
        --speech ../shared/data/speech/librivox/*.wav --seconds 60 [--keyframes examples/keyframes.toml] \\
        [--repeats 3] [--render] --json benchmarks/results/animate_startup_model1.json

Each repeat is a new Python process (so the imports and numba's cache loads are paid as the command
pays them; the model files are in the page cache after the first) that runs the command's phases one
after another in one thread, with the one-BLAS-thread budget `hierface animate` gives each of its two
start-up threads, and reports each phase's CPU time (``time.thread_time``; a loaded host inflates
it far less than wall time):

* ``imports`` -- the modules the command imports (numpy, scipy, numba, OpenCV, PyAV and hierface's);
* ``model_load`` -- :meth:`HierarchicalModel.load` (the manifest; arrays are memory-mapped);
* ``node_models`` -- every node's model read, its arrays checked against the manifest's checksums;
* ``renderer`` -- :func:`make_renderer` (the reconstruction's folded arrays: look-up-table keys through
  each node's model, luminance folds, colour columns; merge operators; the background footage's
  frame table);
* ``warm_up`` -- :meth:`Renderer.warm_up` (numba loading its compiled kernels from the disk cache, the
  footage's first frames, five frames rendered);
* ``speech`` -- :func:`animation_tracks`: speech features and the default method's synthesis, keyframes;
* with ``--render``: ``render_video`` -- the whole animation rendered and encoded (process CPU, every
  thread), for scale.

The command runs the renderer's preparation and the speech in two threads at once, so its wall-clock
start-up is shorter than this sum; the CPU is what it costs either way. Medians over ``--repeats``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_visual_speech import _commit, _cpu  # noqa: E402

PHASES = r'''
import json, sys, time
t0 = time.thread_time()
import numpy as np
from hierface.cli import main as _cli  # (the command line's own imports)
from hierface.cluster.budget import thread_budget
from hierface.hierarchy.model import HierarchicalModel
from hierface.render.renderer import VIDEO_CHROMA_STEP, make_renderer, render_video
from hierface.synthesis.animate import animation_tracks
out = {"imports": time.thread_time() - t0}
model_dir, speech, keyframes, video, render = sys.argv[1:6]
def phase(name, fn):
    c = time.thread_time()
    value = fn()
    out[name] = time.thread_time() - c
    return value
with thread_budget(1):
    model = phase("model_load", lambda: HierarchicalModel.load(model_dir))
    phase("node_models", lambda: [model.node_model(n) for n in model.node_names])
    renderer = phase("renderer", lambda: make_renderer(model, fps=50, background="corpus",
                                                       background_mode="pingpong", chroma_step=VIDEO_CHROMA_STEP))
    phase("warm_up", renderer.warm_up)
    anim = phase("speech", lambda: animation_tracks(model, speech=speech,
                                                    keyframes=None if keyframes == "none" else keyframes))
    if render == "1":
        c = time.process_time()
        render_video(model, anim.tracks, video, rate=anim.rate, fps=50, audio=anim.audio,
                     audio_rate=anim.audio_rate, progress=False, renderer=renderer)
        out["render_video"] = time.process_time() - c
        out["frames"] = int(round(anim.duration_s * 50))
print("PHASES " + json.dumps(out))
'''


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, type=Path)
    ap.add_argument("--speech", required=True, type=Path, nargs="+", help="speech (several files: their concatenation)")
    ap.add_argument("--seconds", type=float, help="loop the speech to this many seconds")
    ap.add_argument("--keyframes", default="examples/keyframes.toml", help="keyframe file, or 'none'")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--render", action="store_true", help="also render and encode the animation (for scale)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be at least 1")
    import numpy as np
    import soundfile as sf

    from hierface.speech.audio import load_speech

    with tempfile.TemporaryDirectory() as tmp:
        parts = [load_speech(p) for p in args.speech]
        rate = parts[0][1]
        audio = np.concatenate([a for a, r in parts if r == rate])
        if args.seconds is not None:
            audio = np.resize(audio, int(round(args.seconds * rate)))
        speech = Path(tmp) / "speech.wav"
        sf.write(speech, audio, rate)
        runs = []
        for rep in range(args.repeats):
            cmd = [sys.executable, "-c", PHASES, str(args.model), str(speech), args.keyframes,
                   str(Path(tmp) / "video.mp4"), "1" if args.render else "0"]
            res = subprocess.run(cmd, capture_output=True, text=True)
            line = next((ln for ln in res.stdout.splitlines() if ln.startswith("PHASES ")), None)
            if res.returncode != 0 or line is None:
                raise SystemExit(f"the phase run failed:\n{res.stderr[-2000:]}")
            run = json.loads(line[len("PHASES "):])
            runs.append(run)
            print(f"run {rep + 1}: " + ", ".join(f"{k} {v:.2f}" for k, v in run.items()), flush=True)
    med = {k: round(statistics.median(r[k] for r in runs), 3) for k in runs[0]}
    start_up = ("imports", "model_load", "node_models", "renderer", "warm_up", "speech")
    med["start_up_total"] = round(sum(med[k] for k in start_up), 3)
    result = {"machine": _cpu(), "date": time.strftime("%Y-%m-%d %H:%M"), "commit": _commit(), "model": str(args.model),
              "audio_s": round(len(audio) / rate, 2), "keyframes": args.keyframes, "median_cpu_s": med, "runs": runs,
              "load_avg": [round(x, 2) for x in __import__("os").getloadavg()], "command": " ".join(sys.argv)}
    print("start-up CPU (s, medians): " + ", ".join(f"{k} {med[k]:.2f}" for k in start_up)
          + f"; total {med['start_up_total']:.2f}"
          + (f"; render_video {med['render_video']:.2f} s for {int(med['frames'])} frames" if "render_video" in med else ""))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
