"""Where the compositing's CPU goes, and what compositing on yuv420p planes could save.

Usage (from a fresh clone after ``make install``)::

    .venv/bin/python benchmarks/bench_composite.py --model MODEL [--keyframes examples/keyframes.toml] \\
        [--frames 400] [--repeats 3] [--json benchmarks/results/composite.json]

The animation is ``bench_animate.py``'s without speech (the eyes and brows from the keyframe file,
the mouth from the corpus's own mouth parameters, 50 fps, the corpus background), rendered by a
renderer made as ``render_video`` makes it (the chroma grid) and warmed up, with BLAS and OpenCV on
one thread (as ``render_video`` runs them). The frames are reconstructed once; then, ``--repeats``
times, ``Renderer._output_frame`` composites every frame (what ``render_video``'s compositing
thread does with each reconstruction):

* ``composite_ms`` -- CPU per frame (``time.thread_time``), uninstrumented passes;
* ``pieces_ms`` -- the same with each piece timed: the background warp (``_warp_frame``; inside
  it its coarse maps, their ``cv2.resize`` and the ``cv2.remap`` of the ring's box), the face
  (``_paint_face``: the compiled texture warp), the rigid fit (``_face_shape``), the unsharp mask,
  the blend's distance transform and ``blend_face``; ``other_ms`` is the rest (numpy and Python);
* ``yuv420p`` -- what the colour-dependent pieces cost on the frame's yuv420p planes instead of
  RGB, measured on the first 100 frames' own arguments: the ring box's remap (Y at full resolution, U and
  V at half resolution with the maps halved), the blend (Y, then U and V at half resolution), the
  unsharp mask (the same planes), the face's texture warp (``face``: on planes only the half-resolution
  pass is counted, as if the full-resolution Y pass were free), and the encoder's RGB -> yuv420p
  conversion that planes would make unnecessary. The pieces that do not depend on the colour layout
  (maps, scans, the fit) are left out: compositing in yuv420p cannot save more than
  ``yuv420p.saving_ms`` per frame.

The CPU model, load and commit are recorded; figures are medians over ``--repeats``.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_animate import _tracks  # noqa: E402
from bench_visual_speech import _commit, _cpu  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
# the renderer module's names timed as pieces (module-level kernels and helpers)
_FUNCTIONS = ("warp_texture_rgb", "triangle_inverse_map", "unsharp_mask", "blend_face")
_METHODS = ("_warp_frame", "_coarse_maps", "_paint_face", "_face_shape")
_CV2 = ("remap", "resize", "distanceTransform")
_KEEP = 100  # frames whose colour-dependent calls are re-run on planes
_KEPT = ("cv2.remap", "blend_face", "unsharp_mask", "warp_texture_rgb")


class _Timers:
    """Thread-CPU totals per piece; optionally keeps the arguments of the colour-dependent calls."""

    def __init__(self) -> None:
        self.total: collections.Counter = collections.Counter()
        self.calls: dict[str, list] = collections.defaultdict(list)
        self.keep = False

    def timed(self, name: str, fn):
        def run(*args, **kwargs):
            t = time.thread_time()
            out = fn(*args, **kwargs)
            self.total[name] += time.thread_time() - t
            if self.keep and name in _KEPT and len(self.calls[name]) < _KEEP:
                self.calls[name].append(_snapshot(name, args, out))
            return out
        return run


def _snapshot(name: str, args, out):
    """Copies of what a colour-dependent call worked on (the plane estimate re-runs it)."""
    if name == "cv2.remap":  # (image, maps, None, ...): the box's result is out
        return np.array(args[0]), np.array(args[1]), out.shape
    if name == "blend_face":  # (region, face, distance, mask, band) after the blend
        return tuple(np.array(a) for a in args[:4]) + (float(args[4]),)
    if name == "warp_texture_rgb":  # (src, dst, tris, x0, y0, texture, index, ref_h, ref_w, matrix, out, covered)
        return tuple(np.array(a) if isinstance(a, np.ndarray) else a for a in args)
    return (np.array(args[0]),)


class _CvProxy:
    """The ``cv2`` module as the renderer sees it, with a few functions timed."""

    def __init__(self, cv2, timers: _Timers) -> None:
        self._cv2 = cv2
        for n in _CV2:
            setattr(self, n, timers.timed("cv2." + n, getattr(cv2, n)))

    def __getattr__(self, name):
        return getattr(self._cv2, name)


@contextlib.contextmanager
def _instrumented(timers: _Timers):
    """Time the renderer's pieces for the block (the module's names and methods restored after)."""
    import cv2

    import hierface.render.renderer as R

    saved = {n: getattr(R, n) for n in _FUNCTIONS + ("cv2",)}
    saved_methods = {n: getattr(R.Renderer, n) for n in _METHODS}
    try:
        for n in _FUNCTIONS:
            setattr(R, n, timers.timed(n, saved[n]))
        R.cv2 = _CvProxy(cv2, timers)
        for n in _METHODS:
            setattr(R.Renderer, n, timers.timed(n, saved_methods[n]))
        yield
    finally:
        for n, v in saved.items():
            setattr(R, n, v)
        for n, v in saved_methods.items():
            setattr(R.Renderer, n, v)


def _cpu_ms(fn, repeats: int = 5) -> float:
    """Median thread CPU (ms) of ``fn()``."""
    out = []
    for _ in range(repeats):
        t = time.thread_time()
        fn()
        out.append(1000 * (time.thread_time() - t))
    return statistics.median(out)


def _half(a: np.ndarray) -> np.ndarray:
    """Every second row and column (a half-resolution stand-in of the same content)."""
    return np.ascontiguousarray(a[::2, ::2])


def _planes_estimate(timers: _Timers, frames: list[np.ndarray]) -> dict:
    """The colour-dependent calls on RGB (as captured) against the same work on yuv420p planes."""
    import cv2

    from hierface.render.kernels import blend_face, warp_texture_rgb
    from hierface.render.postprocess import unsharp_mask

    rgb = collections.Counter()
    yuv = collections.Counter()
    for image, maps, _ in timers.calls["cv2.remap"]:
        planes = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2YUV_I420)
        h, w = image.shape[:2]
        y, u, v = planes[:h], planes[h:h + h // 4].reshape(h // 2, w // 2), planes[h + h // 4:].reshape(h // 2, w // 2)
        cmaps = np.ascontiguousarray(_half(maps) * 0.5)
        kw = {"borderMode": cv2.BORDER_REPLICATE}
        rgb["remap"] += _cpu_ms(lambda: cv2.remap(image, maps, None, cv2.INTER_LINEAR, **kw))
        yuv["remap"] += _cpu_ms(lambda: (cv2.remap(y, maps, None, cv2.INTER_LINEAR, **kw),
                                         cv2.remap(u, cmaps, None, cv2.INTER_LINEAR, **kw),
                                         cv2.remap(v, cmaps, None, cv2.INTER_LINEAR, **kw)))
    for region, face, dist, mask, band in timers.calls["blend_face"]:
        ry = np.ascontiguousarray(region[:, :, :1])
        fy = np.ascontiguousarray(face[:, :, :1])
        ruv, fuv = _half(region[:, :, 1:]), _half(face[:, :, 1:])
        dh, mh = _half(dist) * 0.5, _half(mask)
        rgb["blend"] += _cpu_ms(lambda: blend_face(region.copy(), face, dist, mask, band))
        yuv["blend"] += _cpu_ms(lambda: (blend_face(ry.copy(), fy, dist, mask, band),
                                         blend_face(ruv.copy(), fuv, dh, mh, band / 2)))
    for (face,) in timers.calls["unsharp_mask"]:
        rgb["unsharp"] += _cpu_ms(lambda: unsharp_mask(face))
        fy, fuv = np.ascontiguousarray(face[:, :, 0]), _half(face[:, :, 1:])
        yuv["unsharp"] += _cpu_ms(lambda: (unsharp_mask(fy), unsharp_mask(fuv)))
    for args in timers.calls["warp_texture_rgb"]:
        # the face at half resolution (the U and V planes' pass); a Y pass at full resolution comes on top,
        # so against the full-resolution RGB pass this bounds what planes could save from above
        src, dst, tris, x0, y0, tex, index, rh, rw, mat, out, cov = args
        hh, hw = -(-out.shape[0] // 2), -(-out.shape[1] // 2)
        half_dst = np.ascontiguousarray((dst + 0.5) * 0.5 - 0.5)  # pixel centres at half resolution
        rgb["face"] += _cpu_ms(lambda: warp_texture_rgb(src, dst, tris, x0, y0, tex, index, rh, rw, mat,
                                                        np.empty_like(out), np.zeros_like(cov)))
        yuv["face"] += _cpu_ms(lambda: warp_texture_rgb(src, half_dst, tris, x0 // 2, y0 // 2, tex, index, rh, rw, mat,
                                                        np.empty((hh, hw, 3), np.float32),
                                                        np.zeros((hh, hw), np.uint8)))
    for f in frames[:_KEEP]:
        rgb["rgb_to_yuv420p"] += _cpu_ms(lambda: cv2.cvtColor(f, cv2.COLOR_RGB2YUV_I420))
    n = min(len(frames), _KEEP)
    rows = {k: {"rgb_ms": round(rgb[k] / n, 4), "yuv420p_ms": round(yuv[k] / n, 4)} for k in rgb}
    saving = sum(rgb.values()) / n - sum(yuv.values()) / n
    return {"pieces": rows, "saving_ms": round(saving, 4)}


def measure(model_dir: str, *, keyframes: str, frames: int, repeats: int) -> dict:
    import cv2
    from threadpoolctl import threadpool_limits

    from hierface.hierarchy.model import HierarchicalModel
    from hierface.render.renderer import VIDEO_CHROMA_STEP, make_renderer, prepare_tracks

    model = HierarchicalModel.load(model_dir)
    tracks, mouth = _tracks(model, keyframes, None)
    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(limits=1):
            r = make_renderer(model, fps=50, chroma_step=VIDEO_CHROMA_STEP)
            r.warm_up()
            tr, n = prepare_tracks(model, tracks, rate=50, fps=50)
            n = min(n, frames)
            recs = list(r.rec.stream(({k: tr[k][i] for k in tr} for i in range(n)), batch=64, first_batch=8))
            images = [r._output_frame(i, rec).image for i, rec in enumerate(recs)]  # footage decoded, data kept
            plain, timed = [], []
            pieces: dict[str, list[float]] = collections.defaultdict(list)
            timers = _Timers()
            for rep in range(repeats):
                t = time.thread_time()
                for i, rec in enumerate(recs):
                    r._output_frame(i, rec)
                plain.append(1000 * (time.thread_time() - t) / n)
                timers.total.clear()
                with _instrumented(timers):
                    t = time.thread_time()
                    for i, rec in enumerate(recs):
                        r._output_frame(i, rec)
                    timed.append(1000 * (time.thread_time() - t) / n)
                for k, v in timers.total.items():
                    pieces[k].append(1000 * v / n)
            # one more pass (not timed) keeps the colour-dependent calls' arguments
            timers.keep = True
            with _instrumented(timers):
                for i, rec in enumerate(recs[:_KEEP]):
                    r._output_frame(i, rec)
            yuv = _planes_estimate(timers, images)
    finally:
        cv2.setNumThreads(cv_threads)
    med = {k: round(statistics.median(v), 4) for k, v in sorted(pieces.items())}
    # the pieces nest: _warp_frame holds _coarse_maps (triangle_inverse_map, resize) and the remap;
    # _paint_face holds warp_texture_rgb; the rest are called by composite itself
    top = ("_warp_frame", "_paint_face", "_face_shape", "unsharp_mask", "cv2.distanceTransform", "blend_face")
    timed_med = statistics.median(timed)
    return {"frames": n, "repeats": repeats, "mouth": mouth, "hierarchy": model.spec.name,
            "frame_size": list(images[0].shape[1::-1]),
            "composite_ms": round(statistics.median(plain), 4), "composite_ms_runs": [round(x, 4) for x in plain],
            "instrumented_ms": round(timed_med, 4), "pieces_ms": med,
            "other_ms": round(timed_med - sum(med.get(k, 0.0) for k in top), 4), "yuv420p": yuv}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--keyframes", default="examples/keyframes.toml",
                    help="keyframe file for the eyes and brows ('none' for a model without them)")
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if args.frames < 1 or args.repeats < 1:
        ap.error("--frames and --repeats must be positive")
    import os

    result = measure(args.model, keyframes=args.keyframes, frames=args.frames, repeats=args.repeats)
    out = {"machine": _cpu(), "date": time.strftime("%Y-%m-%d %H:%M"), "commit": _commit(), "model": args.model,
           "load_avg": os.getloadavg(), "command": " ".join(sys.argv), **result}
    print(f"{result['hierarchy']}, {result['frames']} frames at 50 fps: compositing {result['composite_ms']:.3f} ms "
          f"of CPU per frame ({result['instrumented_ms']:.3f} ms instrumented)")
    for k, v in result["pieces_ms"].items():
        print(f"  {k:24s} {v:.3f} ms")
    print(f"  {'(other: numpy, Python)':24s} {result['other_ms']:.3f} ms")
    for k, v in result["yuv420p"]["pieces"].items():
        print(f"yuv420p {k}: {v['rgb_ms']:.3f} ms on RGB, {v['yuv420p_ms']:.3f} ms on planes")
    print(f"compositing on yuv420p planes could save at most {result['yuv420p']['saving_ms']:.3f} ms per frame")
    dest = args.json or RESULTS / "composite.json"
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(out, indent=1, default=float) + "\n")
    print(f"wrote {dest}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
