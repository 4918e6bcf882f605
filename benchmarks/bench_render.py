"""Reconstruction and rendering benchmarks (thesis Ch. 9).

Usage::

    .venv/bin/python benchmarks/bench_render.py \
        --model model1=bench_work/m1 --model model2=bench_work/m2 \
        --observations 5 --speed-frames 150 --repeats 3 --figures bench_work/render_figs \
        --json benchmarks/results/render.json

Measures, per model: PSNR (dB) and luminance RMS (0-255) of the face region
(inside the synthetic face mask) of training observations re-rendered from
their own parameters, with and without parent approximation and unsharp
masking; the LUT flicker (mean |dI/dt| of the merged hue, grey levels per
frame) with and without the Sec. 8.3 filter (and of the original frames' shape-free face texture, for reference); and, for the first model, the
renderer's frames/s with background and the ratio of ``render + encode`` wall
time to encoding the same frames alone (medians over ``--repeats``). Prints a
table and writes JSON; ``--figures`` writes frame strips (every 5th frame,
original above reconstruction, face crops upscaled 2x).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def _face_metrics(model, obs, corpus, **opts):
    from hierface.commands.reconstruct_cmd import face_metrics
    from hierface.render.renderer import corpus_background, make_renderer, render_stream

    sl = slice(obs.frame_start, obs.frame_stop)
    tracks = {n: model.params(n)["c"][sl] for n in model.node_names if n != model.spec.root.name}
    seq, bfps = corpus_background(model, observation=obs.name, corpus=corpus)
    r = make_renderer(model, fps=corpus.fps, background=seq, background_fps=bfps, **opts)
    se = sy = 0.0
    npx = 0
    frames, recs, orig_i = [], [], []
    root = model.node_model(model.spec.root.name)
    for k, (orig, fr) in enumerate(zip(corpus.iter_frames(obs.frame_start, obs.frame_stop),
                                       render_stream(model, tracks, rate=corpus.fps, fps=corpus.fps, renderer=r))):
        orig_i.append(root.sample(orig, corpus.landmarks[obs.frame_start + k])[:, 1])
        a, b, c = face_metrics(orig, fr.image, fr.mask)
        se, sy, npx = se + a, sy + b, npx + c
        frames.append((orig, fr.image, fr.mask))
        recs.append(fr.reconstruction)
    mse = se / (3 * npx)
    orig_flicker = float(np.abs(np.diff(np.array(orig_i) * 255.0, axis=0)).mean())
    return {"psnr_db": 10 * np.log10(255.0 ** 2 / mse), "luminance_rms": float(np.sqrt(sy / npx)),
            "original_dI": orig_flicker}, frames, recs


def _flicker(recs) -> float:
    """Mean over frames of the mean |I_t+1 - I_t| of the merged (pre-approximation) texture, 0-255 units."""
    h = np.array([r.merged[:, 1] for r in recs]) * 255.0
    return float(np.abs(np.diff(h, axis=0)).mean())


def _strip(frames, path: Path, *, step: int = 5, n: int = 10) -> None:
    from PIL import Image

    masks = np.array([m for _, _, m in frames])
    ys, xs = np.nonzero(masks.any(axis=0))
    y0, y1, x0, x1 = max(ys.min() - 8, 0), ys.max() + 9, max(xs.min() - 8, 0), xs.max() + 9
    cols = [np.vstack([o[y0:y1, x0:x1], s[y0:y1, x0:x1]]) for o, s, _ in frames[::step][:n]]
    img = Image.fromarray(np.hstack(cols))
    img.resize((img.width * 2, img.height * 2), Image.NEAREST).save(path)


def _speed(model, corpus, obs_names, n_frames, repeats, fps):
    from hierface.io.encode import VideoWriter
    from hierface.render.renderer import render_frames, render_video

    obs = [corpus.observation(n) for n in obs_names]
    idx = np.concatenate([np.arange(o.frame_start, o.frame_stop) for o in obs])[:n_frames]
    tracks = {n: np.nan_to_num(model.params(n)["c"][idx]) for n in model.node_names if n != model.spec.root.name}
    out = {"render_fps": [], "render_video_s": [], "encode_only_s": [], "ratio": []}
    with tempfile.TemporaryDirectory() as td:
        for _ in range(repeats):
            t = time.perf_counter()
            frames = list(render_frames(model, tracks, rate=corpus.fps, fps=fps, background="corpus",
                                        background_observation=obs_names[0]))
            t_render = time.perf_counter() - t
            t = time.perf_counter()
            render_video(model, tracks, Path(td) / "a.mp4", rate=corpus.fps, fps=fps, background="corpus",
                         background_observation=obs_names[0], progress=False)
            t_video = time.perf_counter() - t
            t = time.perf_counter()
            # the encoder settings render_video uses (x264 veryfast, crf 18, one thread); the default
            # preset (medium) would be a slower baseline and flatter the ratio
            with VideoWriter(Path(td) / "b.mp4", fps=fps, size=(frames[0].shape[1], frames[0].shape[0]), crf=18,
                             preset="veryfast", threads=1) as vw:
                for f in frames:
                    vw.write(f)
            t_enc = time.perf_counter() - t
            out["render_fps"].append(len(frames) / t_render)
            out["render_video_s"].append(t_video)
            out["encode_only_s"].append(t_enc)
            out["ratio"].append(t_video / t_enc)
            del frames
    return {k: statistics.median(v) for k, v in out.items()} | {"n_frames": int(len(idx) * fps / corpus.fps),
                                                                 "repeats": repeats, "fps": fps}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", action="append", required=True, metavar="NAME=DIR")
    ap.add_argument("--observations", type=int, default=5, help="training observations per model (spread)")
    ap.add_argument("--speed-frames", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--fps", type=int, default=25)
    ap.add_argument("--figures", type=Path)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    from hierface.corpus.store import Corpus
    from hierface.hierarchy.model import HierarchicalModel

    result = {"machine": f"{platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} cores",
              "date": time.strftime("%Y-%m-%d %H:%M"), "threads": os.environ.get("OMP_NUM_THREADS"), "models": {}}
    if args.figures:
        args.figures.mkdir(parents=True, exist_ok=True)
    first = None
    for spec in args.model:
        name, path = spec.split("=", 1)
        model = HierarchicalModel.load(path)
        corpus = Corpus(model.manifest["corpus"]["path"])
        used_obs = [o for o in corpus.observations if model.used[o.frame_start:o.frame_stop].all()]
        pick = [used_obs[int(i)] for i in np.linspace(0, len(used_obs) - 1, args.observations).round()]
        rows = {}
        variants = {"default": {}, "no_parent_approx": {"parent_approximation": False},
                    "no_unsharp": {"unsharp": False}, "no_lut_smoothing": {"lut_smoothing": False}}
        for vname, opts in variants.items():
            per = []
            for k, obs in enumerate(pick):
                m, frames, recs = _face_metrics(model, obs, corpus, **opts)
                m["flicker_dI"] = _flicker(recs)
                m["observation"] = obs.name
                per.append(m)
                if args.figures and k == 0 and vname in ("default", "no_parent_approx"):
                    _strip(frames, args.figures / f"{name}_{obs.name}_{vname}.png")
            rows[vname] = {"per_observation": per,
                           "median_psnr_db": statistics.median(p["psnr_db"] for p in per),
                           "median_luminance_rms": statistics.median(p["luminance_rms"] for p in per),
                           "median_flicker_dI": statistics.median(p["flicker_dI"] for p in per),
                           "median_original_dI": statistics.median(p["original_dI"] for p in per)}
            print(f"{name:8s} {vname:18s} PSNR {rows[vname]['median_psnr_db']:6.2f} dB   "
                  f"lum RMS {rows[vname]['median_luminance_rms']:5.2f}   "
                  f"|dI/dt| {rows[vname]['median_flicker_dI']:.3f} (original footage {rows[vname]['median_original_dI']:.3f})"
                  f"   ({len(pick)} observations)", flush=True)
        result["models"][name] = {"path": path, "n_used": model.manifest["n_used"],
                                  "observations": [o.name for o in pick], "variants": rows}
        if first is None:
            first = (name, model, corpus, [o.name for o in pick])
    name, model, corpus, names = first
    sp = _speed(model, corpus, names, args.speed_frames, args.repeats, args.fps)
    result["speed"] = {"model": name, **sp}
    print(f"{name}: render (with background, no encoding) {sp['render_fps']:.1f} frames/s; render_video "
          f"{sp['render_video_s']:.2f} s vs encoding alone {sp['encode_only_s']:.2f} s -> ratio {sp['ratio']:.2f} "
          f"({sp['n_frames']} frames at {sp['fps']} fps, median of {sp['repeats']})")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
