"""Animation speed: renderer frames/s, render+encode vs encoding alone, and `hierface animate` vs real time.

Usage::

    .venv/bin/python benchmarks/bench_animate.py --model MODEL [--speech clip.wav ... [--seconds 60]] \\
        [--keyframes examples/keyframes.toml] [--loops N] --repeats 3 --json benchmarks/results/animate.json

The animation is the animate use case: the eyes and brows from the keyframe
file (8 s by default), the mouth from the model's speech stage driven by
``--speech`` when the model has one, otherwise from the training corpus's own
mouth parameters (a moving mouth every frame), everything else at its mean;
rendered at ``--fps`` (50) with the corpus background.

Measured in the same run, medians over ``--repeats``:

* ``startup_s`` — preparing the renderer (model arrays, merge operators, look-up tables);
* ``render_fps`` — :func:`render_frames` alone (reconstruct + composite, no encoding);
* ``reconstruct_ms``, ``composite_ms`` — CPU milliseconds per frame of the reconstruction and of the
  compositing, one after the other in one thread (BLAS and OpenCV at one thread, as render_video runs
  them), and ``encode_ms`` — x264's CPU per frame with one thread (from ``encode_1thread_cpu_s``);
* ``encode_fps`` — encoding the same frames alone (``VideoWriter``, x264 ``veryfast``, crf 18,
  the renderer's settings), the faster of one x264 thread (render_video's default) and x264's
  own thread count (both are recorded);
* ``render_video_s`` and ``ratio`` — :func:`render_video` with the prepared renderer
  (render + encode, as ``animate`` runs it) over encoding alone (issue 4's goal: <= 1.5);
* with ``--speech``: ``animate_s`` — the whole ``hierface animate`` command as the README runs it
  (a child process with the keyframes, the default method (or ``--method``) and background: start-up, model load,
  speech features, synthesis, rendering, encoding), ``x_real_time`` = speech duration /
  ``animate_s`` (issue 7's goal: >= 5 at 50 fps) and ``animate_ratio`` = ``animate_s`` over
  encoding alone (issue 16's goal: <= 1.5 on 60 s of speech, model1, 50 fps);
  ``animate_cpu_s`` and ``encode_1thread_cpu_s`` are their CPU seconds (all threads), which a busy
  machine does not inflate as it does the wall-clock times, and ``animate_cpu_ratio`` their ratio.

``--seconds S`` loops the speech (the files given, one after another) to S seconds. The
commands set their own thread budget, so no thread variables are needed.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_visual_speech import _commit, _cpu  # noqa: E402


def _children_cpu() -> float:
    """User + system CPU seconds of the finished child processes."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _tracks(model, keyframes: str, speech: str | None, method: str | None = None):
    from hierface.synthesis.animate import animation_tracks

    if keyframes == "none":
        keyframes = None
    if speech is not None and "speech" in model.manifest.get("stages", {}):
        anim = animation_tracks(model, speech=speech, keyframes=keyframes, method=method)
        return anim.tracks, f"speech stage ({method or 'default'} method)"
    anim = animation_tracks(model, keyframes=keyframes, seconds=None if keyframes else 8.0)
    tracks = dict(anim.tracks)
    n = anim.n_frames
    mouth = np.nan_to_num(np.asarray(model.params("mouth")["c"], dtype=np.float64))
    mouth = mouth[np.any(mouth != 0, axis=1)]
    tracks["mouth"] = np.resize(mouth, (n, mouth.shape[1]))
    return tracks, "training mouth parameters"


def _video_options() -> dict:
    """The renderer options ``render_video`` and ``hierface animate`` use (the chroma grid; none before it existed)."""
    import hierface.render.renderer as renderer

    step = getattr(renderer, "VIDEO_CHROMA_STEP", None)
    return {} if step is None else {"chroma_step": step}


def _split_cpu(model, renderer, tracks, fps: int) -> tuple[float, float, int]:
    """CPU seconds of the reconstruction and of the compositing of every frame, in this thread alone."""
    from hierface.render.renderer import prepare_tracks

    tr, n = prepare_tracks(model, tracks, rate=50, fps=fps)
    recs = iter(renderer.rec.stream(({k: tr[k][i] for k in tr} for i in range(n)), batch=64, first_batch=8))
    rec_s = comp_s = 0.0
    count = 0
    while True:
        c0 = time.thread_time()
        rec = next(recs, None)
        c1 = time.thread_time()
        rec_s += c1 - c0
        if rec is None:
            return rec_s, comp_s, count
        renderer._output_frame(count, rec)  # (what Renderer.frames does with each reconstruction)
        comp_s += time.thread_time() - c1
        count += 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, type=Path)
    ap.add_argument("--speech", type=Path, nargs="+",
                    help="drive the mouth (and time `hierface animate`) with this audio (several files: their "
                         "concatenation, e.g. for a long input)")
    ap.add_argument("--seconds", type=float,
                    help="loop the speech to this many seconds (e.g. 60 from the few-second LibriVox sentences)")
    ap.add_argument("--keyframes", default="examples/keyframes.toml",
                    help="keyframe file for the eyes and brows ('none' for a model without those nodes, e.g. model2)")
    ap.add_argument("--loops", type=int, default=1,
                    help="play the animation this many times over (a longer run with the same per-frame work; "
                         "without --speech)")
    ap.add_argument("--fps", type=int, default=50)
    ap.add_argument("--method", help="speech -> mouth method of `hierface animate --method` (default: the model's default)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    import cv2

    from hierface.hierarchy.model import HierarchicalModel
    from hierface.io.encode import VideoWriter
    from threadpoolctl import threadpool_limits

    from hierface.render.renderer import make_renderer, render_frames, render_video

    model = HierarchicalModel.load(args.model)
    keep = tempfile.TemporaryDirectory()
    if args.speech is not None and (len(args.speech) > 1 or args.seconds is not None):
        import soundfile as sf

        from hierface.speech.audio import load_speech

        parts = [load_speech(p) for p in args.speech]
        rate = parts[0][1]
        joined_audio = np.concatenate([a for a, r in parts if r == rate])
        if args.seconds is not None:
            joined_audio = np.resize(joined_audio, int(round(args.seconds * rate)))
        joined = Path(keep.name) / "speech.wav"
        sf.write(joined, joined_audio, rate)
        args.speech = joined
    elif args.speech is not None:
        args.speech = args.speech[0]
    tracks, mouth_source = _tracks(model, args.keyframes, None if args.speech is None else str(args.speech),
                                  args.method)
    if args.loops > 1:
        if args.speech is not None:
            ap.error("--loops is for animations without --speech (give a longer recording instead)")
        tracks = {k: np.tile(v, (args.loops, 1)) for k, v in tracks.items()}
        mouth_source += f", the animation played {args.loops} times"
    n = next(iter(tracks.values())).shape[0]
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        video = _video_options()
        for rep in range(args.repeats):
            t0 = time.perf_counter()
            renderer = make_renderer(model, fps=args.fps, **video)
            startup = time.perf_counter() - t0
            t0 = time.perf_counter()
            with threadpool_limits(limits=1, user_api="blas"):  # render_video's own budget
                frames = list(render_frames(model, tracks, rate=50, fps=args.fps, renderer=renderer))
            render_s = time.perf_counter() - t0
            cv_threads = cv2.getNumThreads()
            cv2.setNumThreads(1)
            try:
                with threadpool_limits(limits=1, user_api="blas"):
                    rec_cpu, comp_cpu, n_split = _split_cpu(model, make_renderer(model, fps=args.fps, **video),
                                                            tracks, args.fps)
            finally:
                cv2.setNumThreads(cv_threads)
            n_out = len(frames)
            size = (frames[0].shape[1], frames[0].shape[0])
            # encoding alone, with render_video's settings: one x264 thread (its default) and x264's own
            # thread count; the ratio is taken against the faster of the two
            enc, enc_cpu = {}, {}
            for threads in (1, None):
                t0, c0 = time.perf_counter(), time.process_time()
                with VideoWriter(Path(tmp) / "encode.mp4", fps=args.fps, size=size, crf=18, preset="veryfast",
                                 threads=threads) as vw:
                    for f in frames:
                        vw.write(f)
                enc[threads] = time.perf_counter() - t0
                enc_cpu[threads] = time.process_time() - c0
            encode_s = min(enc.values())
            del frames
            renderer = make_renderer(model, fps=args.fps, **video)
            t0 = time.perf_counter()
            render_video(model, tracks, Path(tmp) / "video.mp4", rate=50, fps=args.fps, progress=False,
                         renderer=renderer)
            video_s = time.perf_counter() - t0
            run = {"startup_s": startup, "render_fps": n_out / render_s, "encode_fps": n_out / encode_s,
                   "encode_s": encode_s, "encode_1thread_s": enc[1], "encode_auto_threads_s": enc[None],
                   "encode_1thread_cpu_s": enc_cpu[1], "reconstruct_ms": 1000 * rec_cpu / n_split,
                   "composite_ms": 1000 * comp_cpu / n_split, "encode_ms": 1000 * enc_cpu[1] / n_out,
                   "render_video_s": video_s, "render_video_fps": n_out / video_s, "ratio": video_s / encode_s}
            if args.speech is not None and "speech" in model.manifest.get("stages", {}):
                out = Path(tmp) / "animate.mp4"
                cmd = [str(Path(sys.executable).parent / "hierface"), "-q", "animate", str(args.model), "--speech",
                       str(args.speech), "--fps", str(args.fps), "--out", str(out)]
                if args.keyframes != "none":
                    cmd[-2:-2] = ["--keyframes", args.keyframes]
                if args.method:
                    cmd[-2:-2] = ["--method", args.method]
                t0, c0 = time.perf_counter(), _children_cpu()
                subprocess.run(cmd, check=True)
                run["animate_s"] = time.perf_counter() - t0
                run["animate_cpu_s"] = _children_cpu() - c0
                run["x_real_time"] = (n / 50) / run["animate_s"]
                run["animate_ratio"] = run["animate_s"] / encode_s
                run["animate_cpu_ratio"] = run["animate_cpu_s"] / enc_cpu[1]
            runs.append(run)
            print(f"run {rep + 1}: " + ", ".join(f"{k} {v:.2f}" for k, v in run.items()), flush=True)
    med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    result = {"machine": _cpu(),
              "date": time.strftime("%Y-%m-%d %H:%M"), "threads": os.environ.get("OMP_NUM_THREADS"),
              "model": str(args.model), "hierarchy": model.spec.name, "n_frames": int(n * args.fps / 50),
              "fps": args.fps, "method": args.method, "mouth": mouth_source, "keyframes": args.keyframes, "median": med, "runs": runs,
              "load_avg": os.getloadavg(), "commit": _commit(), "command": " ".join(sys.argv)}
    print(f"{model.spec.name}: {result['n_frames']} frames at {args.fps} fps ({mouth_source}); startup "
          f"{med['startup_s']:.2f} s; render {med['render_fps']:.1f} frames/s; encode alone {med['encode_fps']:.1f} "
          f"frames/s; render_video / encode alone = {med['ratio']:.2f}; CPU per frame: reconstruction "
          f"{med['reconstruct_ms']:.2f} ms, compositing {med['composite_ms']:.2f} ms, x264 {med['encode_ms']:.2f} ms"
          + (f"; animate {med['animate_s']:.2f} s = {med['x_real_time']:.2f}x real time = {med['animate_ratio']:.2f}x "
             "encoding alone" if "animate_s" in med else ""))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
