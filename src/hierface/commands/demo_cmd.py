"""``hierface demo``: the whole pipeline on a built-in default or on your video."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the pipeline on a built-in synthetic speaker (or --video) and write a report",
                       description="Run every stage of hierface on a generated speaker (no data needed) or on your "
                                   "own recording, and write OUT/report.md with images.")
    p.add_argument("--out", default="demo", metavar="DIR", help="output folder (default: demo)")
    p.add_argument("--video", action="append", default=[], metavar="VIDEO",
                   help="your own recording(s) of one speaker, front-on (repeat for several); one take of a "
                        "minute or more is enough: it is checked first, cut into utterances and the last are held out")
    p.add_argument("--minutes", type=float, default=1.5, help="length of the synthetic speaker (default 1.5)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=2)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from hierface.demo import run_demo

    report = run_demo(args.out, videos=args.video, minutes=args.minutes, seed=args.seed, jobs=args.jobs,
                      progress=not args.quiet)
    print(f"demo finished: {report}")
    return 0
