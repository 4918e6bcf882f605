"""``hierface synth-speaker``: generate a synthetic talking-face corpus to try hierface on."""

from __future__ import annotations

import argparse
import json

from hierface.errors import HierfaceError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``synth-speaker`` sub-command."""
    p = subparsers.add_parser(
        "synth-speaker",
        help="generate a synthetic speaker video corpus (offline TTS + animated face photo)",
        description=(
            "Speak varied sentences with espeak-ng and animate a face photograph to them. "
            "Writes clips/sNNN.mp4 + clips/sNNN.align (GRID-style), speaker.mp4, truth.npz "
            "(true landmarks) and manifest.json into --out."
        ),
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--minutes", type=float, default=3.0, help="approximate length in minutes (default 3)")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same output)")
    p.add_argument("--voice", default="en-us", help="espeak-ng voice (default en-us)")
    p.add_argument("--noise", type=float, default=1.0, help="camera noise s.d. in grey levels (default 1)")
    p.add_argument("--format", choices=("text", "json"), default="text", help="output format")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the generator and print what it wrote."""
    from hierface.io.files import check_output_dir
    from hierface.synthspeaker import generate_speaker

    if args.minutes <= 0:
        raise HierfaceError("--minutes must be positive, e.g. --minutes 3")
    check_output_dir(args.out)
    progress = None if not getattr(args, "quiet", False) else False
    g = generate_speaker(args.out, minutes=args.minutes, seed=args.seed, voice=args.voice,
                         noise=args.noise, progress=progress)
    if args.format == "json":
        print(json.dumps({
            "out_dir": str(g.out_dir), "video": str(g.video), "clips": [str(c) for c in g.clips],
            "alignments": [str(a) for a in g.alignments], "truth": str(g.truth), "manifest": str(g.manifest),
            "n_frames": g.n_frames, "duration": g.duration, "fps": g.fps,
        }, indent=2))
    else:
        print(f"wrote {g.out_dir}/")
        print(f"  speaker.mp4    {g.n_frames} frames, {g.duration:.1f} s at {g.fps} fps (H.264 + AAC)")
        print(f"  clips/         {len(g.clips)} clips (.mp4) with GRID-style word alignments (.align)")
        print("  truth.npz      true landmarks (F, 68, 2), visemes, phonemes, blinks, brow raises")
        print("  manifest.json  texts, timings, seed and provenance")
    return 0
