"""``hierface reconstruct``: re-render a training observation from its own encoded parameters."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

log = logging.getLogger("hierface")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reconstruct", help="re-render a training observation from its encoded parameters (the system's ceiling)",
        description="Re-render a training observation of a model's corpus from the model's own per-frame appearance "
                    "parameters (every node's c), with the observation's audio, and report how close the face "
                    "region is to the original frames (PSNR in dB and luminance RMS in grey levels 0-255, inside "
                    "the synthetic face mask).")
    p.add_argument("model", metavar="MODEL", help="model directory (from `hierface train`)")
    p.add_argument("--observation", required=True, metavar="NAME", help="observation (sentence) of the model's corpus")
    p.add_argument("--out", required=True, metavar="MP4", help="output video")
    p.add_argument("--compare", action="store_true", help="original and reconstruction side by side")
    p.add_argument("--fps", type=int, choices=[25, 50], default=None,
                   help="output frame rate (default: the corpus rate); parameters are resampled")
    p.add_argument("--background", choices=["corpus", "none"], default="corpus",
                   help="corpus: paste into the observation's own frames (default); none: the face alone")
    p.add_argument("--no-parent-approximation", action="store_true", help="skip Sec. 9.2 (shows merge seams)")
    p.add_argument("--unsharp", dest="unsharp", action="store_true", default=None,
                   help="apply the Sec. 9.3 unsharp mask (default: the hierarchy's setting)")
    p.add_argument("--no-unsharp", dest="unsharp", action="store_false", help="no unsharp mask")
    p.add_argument("--no-lut-smoothing", action="store_true", help="no temporal filter on looked-up hue/saturation")
    p.add_argument("--json", action="store_true", help="machine-readable result on stdout")
    p.set_defaults(func=_reconstruct)


def face_metrics(original: np.ndarray, synthetic: np.ndarray, mask: np.ndarray) -> tuple[float, float, int]:
    """(squared-error sum over RGB, squared luminance error sum, pixel count) inside ``mask`` (uint8 frames)."""
    from hierface.models.colour import rgb_to_yiq

    if not mask.any():
        return 0.0, 0.0, 0
    a = original[mask].astype(np.float64)
    b = synthetic[mask].astype(np.float64)
    se = float(np.sum((a - b) ** 2))
    ya = rgb_to_yiq(a)[:, 0]
    yb = rgb_to_yiq(b)[:, 0]
    return se, float(np.sum((ya - yb) ** 2)), int(mask.sum())


def reconstruct_observation(model_dir: str | Path, observation: str, out: str | Path, *, compare: bool = False,
                            fps: float | None = None, background: str = "corpus", parent_approximation: bool = True,
                            unsharp: bool | None = None, lut_smoothing: bool = True, progress: bool = True) -> dict:
    """Re-render ``observation`` from the model's stored parameters into ``out`` and measure the face region.

    Returns a dict with ``psnr_db``, ``luminance_rms``, ``n_frames``, ``fps`` and the options.

    Raises
    ------
    CorpusError
        The model's corpus is missing, or the observation is not in it.
    """
    from hierface.corpus.store import Corpus
    from hierface.errors import CorpusError
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.io.encode import VideoWriter
    from hierface.render.renderer import corpus_background, make_renderer, render_stream

    model = HierarchicalModel.load(model_dir)
    cpath = model.manifest.get("corpus", {}).get("path")
    if not cpath or not (Path(cpath) / "manifest.json").exists():
        raise CorpusError(f"model {model_dir} was trained on the corpus at {cpath}, which is not there any more; "
                          "reconstruct needs its frames and audio - put the corpus back at that path")
    corpus = Corpus(cpath)
    obs = corpus.observation(observation)
    rate = corpus.fps
    fps = rate if fps is None else float(fps)
    sl = slice(obs.frame_start, obs.frame_stop)
    tracks = {n: model.params(n)["c"][sl] for n in model.node_names if n != model.spec.root.name}
    unused = int((~model.used[sl]).sum())
    if unused == obs.n_frames:
        raise CorpusError(f"observation {observation!r} was not used to train this model (no parameters); "
                          "pick a training observation")
    if unused:
        log.warning("%d of %d frames of %s were not used in training; they are rendered at the mean", unused,
                    obs.n_frames, observation)
    opts = dict(parent_approximation=parent_approximation, unsharp=unsharp, lut_smoothing=lut_smoothing)
    if background == "corpus":
        seq, bfps = corpus_background(model, observation=observation, mode="loop", corpus=corpus)
        renderer = make_renderer(model, fps=fps, background=seq, background_fps=bfps, **opts)
    else:
        renderer = make_renderer(model, fps=fps, background="none", **opts)
    n_out = int(round(obs.n_frames * fps / rate))
    frames = render_stream(model, tracks, rate=rate, fps=fps, n_frames=n_out, renderer=renderer)
    originals = corpus.iter_frames(obs.frame_start, obs.frame_stop)
    if progress:
        from hierface.progress import progress_bar

        frames = progress_bar(frames, total=n_out, desc="reconstruct", unit="frame", leave=False)
    audio = corpus.observation_audio(observation)
    W, H = corpus.frame_size
    size = (2 * W, H) if compare else (W, H)
    se = sl2 = 0.0
    npx = 0
    orig, orig_idx = None, -1
    with VideoWriter(out, fps=fps, size=size, audio=audio, audio_rate=corpus.audio_sample_rate) as vw:
        for i, fr in enumerate(frames):
            k = min(int(np.floor(i * rate / fps + 1e-9)), obs.n_frames - 1)
            while orig_idx < k:
                orig = next(originals)
                orig_idx += 1
            if background == "corpus":
                a, b, c = face_metrics(orig, fr.image, fr.mask)
            else:  # the face is at the median training pose: compare against the original at the aligned shape
                a, b, c = 0.0, 0.0, 0
            se, sl2, npx = se + a, sl2 + b, npx + c
            vw.write(np.hstack([orig, fr.image]) if compare else fr.image)
    result = {"observation": observation, "out": str(out), "n_frames": n_out, "fps": fps,
              "background": background, "parent_approximation": parent_approximation,
              "unsharp": renderer.rec.unsharp, "lut_smoothing": lut_smoothing}
    if npx:
        mse = se / (3 * npx)
        result["psnr_db"] = float(10 * np.log10(255.0 ** 2 / mse)) if mse > 0 else float("inf")
        result["luminance_rms"] = float(np.sqrt(sl2 / npx))
    else:
        result["psnr_db"] = result["luminance_rms"] = None
    return result


def _reconstruct(args: argparse.Namespace) -> int:
    from hierface.io.files import check_output_file

    check_output_file(args.out)
    res = reconstruct_observation(args.model, args.observation, args.out, compare=args.compare, fps=args.fps,
                                  background=args.background, parent_approximation=not args.no_parent_approximation,
                                  unsharp=args.unsharp, lut_smoothing=not args.no_lut_smoothing,
                                  progress=not getattr(args, "quiet", False))
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"wrote {res['out']}: {res['n_frames']} frames at {res['fps']:g} fps")
        if res["psnr_db"] is not None:
            print(f"face region: PSNR {res['psnr_db']:.2f} dB, luminance RMS {res['luminance_rms']:.2f} (0-255)")
        else:
            print("face region metrics need --background corpus (the face must sit on the original frames)")
    return 0
