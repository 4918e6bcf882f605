"""``hierface analyse``: sub-facial variation analysis of a trained model (thesis Sec. 10.1).

* ``hierface analyse modes MODEL`` - find which eye / eyebrow / mouth mode does
  what (``MODEL/semantics.json``) and print the table;
* ``hierface analyse blinks MODEL`` - blinks in the eye open/close parameters
  over the training corpus: table, summary, ``blinks.json``, ``blinks.png``;
* ``hierface analyse trajectory MODEL --observation NAME --node N --mode M --out PNG``
  - one parameter over one observation.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

log = logging.getLogger("hierface")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "analyse", help="analyse a trained model: what its eye/brow modes do, blinks, parameter trajectories",
        description="Sub-facial variation analysis (thesis Sec. 10.1): discover the eye open/close, eye widen, "
                    "eyebrow raise, smile and mouth-open modes from the training landmarks; measure blinks "
                    "(onset / apex / offset durations and magnitudes) in the eye parameters; plot any "
                    "parameter over an observation.")
    asub = p.add_subparsers(dest="analysis", metavar="ANALYSIS")
    p.set_defaults(func=lambda args: (p.print_help(), 1)[1])

    m = asub.add_parser("modes", help="find what each eye/eyebrow/mouth mode does; write MODEL/semantics.json",
                        description="Correlate each node's first modes with landmark measures (eyelid aperture, "
                                    "brow height, mouth-corner spread, inner-lip opening) over the training "
                                    "corpus; write MODEL/semantics.json and print the table.")
    _common(m)
    m.add_argument("--refresh", action="store_true", help="recompute even if semantics.json is up to date")
    m.add_argument("--candidates", type=int, default=4, metavar="N",
                   help="leading modes of each node to search (default 4)")
    m.add_argument("--json", action="store_true", help="print the semantics as JSON instead of the table")
    m.set_defaults(func=_modes)

    b = asub.add_parser("blinks", help="detect blinks in the eye open/close parameters over the training corpus",
                        description="Detect blinks (a drop of more than --threshold s.d. below the running-median "
                                    "open level) in each eye's open/close parameter; print a table and summary; "
                                    "write blinks.json and blinks.png (Fig. 10.2-style) to --out.")
    _common(b)
    b.add_argument("--node", choices=["left_eye", "right_eye", "both"], default="both",
                   help="which eye (the speaker's own side; default both)")
    b.add_argument("--out", metavar="DIR", help="directory for blinks.json and blinks.png (default: MODEL/analysis)")
    b.add_argument("--json", action="store_true", help="print the result as JSON instead of the table")
    b.add_argument("--threshold", type=float, default=1.5, metavar="SD",
                   help="drop below the open level that makes a blink, in s.d. of the mode (default 1.5)")
    b.add_argument("--window", type=float, default=3.0, metavar="S",
                   help="running-median window of the open level, seconds (default 3)")
    b.add_argument("--start", type=int, metavar="FRAME", help="first corpus frame of the plotted stretch "
                   "(default: the 10 s with the most blinks)")
    b.add_argument("--width", type=int, default=250, metavar="N", help="frames in the plotted stretch (default 250)")
    b.add_argument("--rows", type=int, default=40, metavar="N", help="blink rows to print (default 40; all in JSON)")
    b.set_defaults(func=_blinks)

    t = asub.add_parser("trajectory", help="plot one appearance parameter over one observation",
                        description="Plot node N's appearance mode M (in s.d.) over one observation of the "
                                    "training corpus, titled with its transcript.")
    _common(t)
    t.add_argument("--observation", required=True, metavar="NAME", help="observation (clip) name, e.g. bbaf2n")
    t.add_argument("--node", required=True, metavar="N", help="node name")
    t.add_argument("--mode", required=True, type=int, metavar="M", help="appearance mode index (from 0)")
    t.add_argument("--out", required=True, metavar="PNG", help="output image")
    t.set_defaults(func=_trajectory)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", metavar="MODEL", help="model directory (from `hierface train`)")
    p.add_argument("--corpus", metavar="DIR", help="the training corpus, if it has moved since training")


def _modes(args: argparse.Namespace) -> int:
    from hierface.errors import SpecError
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.hierarchy.semantics import describe_modes, write_semantics

    if args.candidates < 1:
        raise SpecError("--candidates must be >= 1")
    model = HierarchicalModel.load(args.model)
    sem, path = write_semantics(model, refresh=args.refresh, corpus=args.corpus, n_candidates=args.candidates)
    if args.json:
        print(json.dumps(sem.to_dict(), indent=2))
    else:
        print(describe_modes(model, semantics=sem))
        print(f"\nsaved {path}")
    return 0


def _blinks(args: argparse.Namespace) -> int:
    from hierface.errors import SpecError
    from hierface.evaluation.subfacial import BlinkRule, analyse_blinks, blink_table, plot_blinks
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.io.files import check_output_dir, write_json

    if args.width < 10:
        raise SpecError("--width must be at least 10 frames")
    rule = BlinkRule(threshold_sd=args.threshold, open_window_s=args.window)
    rule.check()
    eyes = {"both": ("left", "right"), "left_eye": ("left",), "right_eye": ("right",)}[args.node]
    out = check_output_dir(args.out if args.out else Path(args.model) / "analysis")
    model = HierarchicalModel.load(args.model)
    res = analyse_blinks(model, eyes=eyes, rule=rule, corpus=args.corpus)
    out.mkdir(parents=True, exist_ok=True)
    data = res.to_dict()
    start, stop = plot_blinks(res, out / "blinks.png", start=args.start, width=args.width)
    data["plot"] = {"file": "blinks.png", "start": start, "stop": stop}
    write_json(out / "blinks.json", data)
    if args.json:
        print(json.dumps(data, indent=2))
    else:
        print(blink_table(res, limit=args.rows))
        print(f"\nwrote {out / 'blinks.json'} and {out / 'blinks.png'} (frames {start}-{stop - 1})")
    return 0


def _trajectory(args: argparse.Namespace) -> int:
    from hierface.evaluation.subfacial import plot_trajectory
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.io.files import check_output_file

    check_output_file(args.out)
    model = HierarchicalModel.load(args.model)
    y = plot_trajectory(model, args.observation, args.node, args.mode, args.out, corpus=args.corpus)
    print(f"wrote {args.out}: {args.node} mode {args.mode} over {args.observation} ({y.size} frames)")
    return 0
