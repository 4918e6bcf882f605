"""``hierface animate``: speech and/or keyframes -> an MP4 of the talking head."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "animate", help="animate the model from speech (mouth) and keyframes (eyes, brows) into an MP4",
        description="Synthesise a talking-head video. --speech drives the speech node (the mouth) with the "
                    "HMCM or SAM; --keyframes drives eyes and eyebrows (see examples/keyframes.toml); the "
                    "result is rendered onto background frames of the training video with the speech as its "
                    "audio track.")
    p.add_argument("model", metavar="MODEL")
    p.add_argument("--speech", metavar="AUDIO", help="speech to animate (WAV, FLAC, MP3, or a video's audio)")
    p.add_argument("--method", choices=["select", "regress", "hmcm", "sam"], default=None,
                   help="speech -> mouth: select (real mouths along the trajectory regressor's path; the default), "
                        "regress (the regressor's own smooth trajectory), hmcm (the thesis's model) or sam "
                        "(docs/synthesis.md compares them)")
    p.add_argument("--trellis", choices=["thesis", "viterbi"], help="HMCM trellis search (default: thesis)")
    p.add_argument("--pathlet", type=int, metavar="L", help="HMCM: pick runs of L consecutive training frames")
    p.add_argument("--hybrid", action="store_true", help="HMCM state selection + SAM projection")
    p.add_argument("--keyframes", metavar="FILE", help="keyframe file (.toml or .json)")
    p.add_argument("--seconds", type=float, help="length when there is no speech (default: the keyframes')")
    p.add_argument("--fps", type=int, choices=[25, 50], default=50, help="output frame rate (default 50)")
    p.add_argument("--background", choices=["corpus", "none"], default="corpus",
                   help="paste onto training-video frames (default) or render the face alone")
    p.add_argument("--background-observation", metavar="NAME", help="corpus observation to use as background")
    p.add_argument("--background-mode", choices=["loop", "pingpong"], default="pingpong")
    p.add_argument("--out", required=True, metavar="MP4")
    p.add_argument("--params-out", metavar="NPZ", help="also save the 50 Hz parameter tracks")
    p.set_defaults(func=_run)


def check_seconds(seconds: float | None) -> None:
    """``--seconds``: finite, positive and at most :data:`~hierface.synthesis.keyframes.MAX_SECONDS`."""
    import math

    from hierface.errors import HierfaceError
    from hierface.synthesis.keyframes import MAX_SECONDS

    if seconds is None:
        return
    if not math.isfinite(seconds) or seconds <= 0:
        raise HierfaceError(f"--seconds {seconds}: give a length in seconds above 0, e.g. --seconds 8")
    if seconds > MAX_SECONDS:
        raise HierfaceError(f"--seconds {seconds:g}: animations are limited to {MAX_SECONDS:g} s "
                            f"({MAX_SECONDS / 3600:g} hour); make several shorter ones")


def _run(args: argparse.Namespace) -> int:
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np

    from hierface.cluster.budget import thread_budget
    from hierface.errors import HierfaceError
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.io.files import check_output_file, write_npz
    from hierface.render.renderer import render_video
    from hierface.synthesis.animate import animation_tracks

    check_seconds(args.seconds)
    check_output_file(args.out)
    if args.params_out:
        check_output_file(args.params_out, option="--params-out")
    opts = {k: v for k, v in (("trellis", args.trellis), ("pathlet", args.pathlet)) if v is not None}
    if args.hybrid:
        opts["hybrid"] = True
    if opts and args.method not in (None, "hmcm"):
        raise HierfaceError("--trellis, --pathlet and --hybrid are HMCM options; use them with --method hmcm")
    method = args.method if args.method is not None else ("hmcm" if opts else None)
    model = HierarchicalModel.load(args.model)
    for name in model.node_names:  # read (and checked) once here: both threads below use every node
        model.node_model(name)
    # the renderer is prepared (folded model arrays, footage, compiled kernels) while the speech is
    # synthesised: two jobs of numpy work, so one BLAS thread each
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="hierface-prepare") as pool, thread_budget(2):
        prepared = pool.submit(_prepared_renderer, model, args)
        anim = animation_tracks(model, speech=args.speech, method=method, keyframes=args.keyframes,
                                seconds=args.seconds, synth_options=opts)
        renderer = prepared.result()
    if args.params_out:
        write_npz(args.params_out, {f"{k}.c": v for k, v in anim.tracks.items()} | {"rate": np.float64(anim.rate)})
    render_video(model, anim.tracks, args.out, rate=anim.rate, fps=args.fps, audio=anim.audio,
                 audio_rate=anim.audio_rate, progress=not args.quiet, renderer=renderer)
    print(f"wrote {args.out}: {anim.duration_s:.2f} s at {args.fps} fps")
    return 0


def _prepared_renderer(model, args: argparse.Namespace):
    """The renderer of ``args``' frame rate and background, warmed up (:meth:`Renderer.warm_up`)."""
    from hierface.render.renderer import VIDEO_CHROMA_STEP, make_renderer

    # (the video is yuv420p: the hue and saturation are reconstructed at the resolution it keeps)
    renderer = make_renderer(model, fps=args.fps, background=args.background,
                             background_observation=args.background_observation,
                             background_mode=args.background_mode, chroma_step=VIDEO_CHROMA_STEP)
    renderer.warm_up()
    return renderer
