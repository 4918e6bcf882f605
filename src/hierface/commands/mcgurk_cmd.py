"""``hierface mcgurk build | serve | analyse``: the McGurk perception experiment (thesis Ch. 12)."""

from __future__ import annotations

import argparse
import json
import logging

log = logging.getLogger("hierface")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("mcgurk", help="McGurk perception experiment: build stimuli, run it in a browser, analyse",
                       description="The McGurk-effect experiment of Cosker (2005) Ch. 12: real and synthetic dubbed "
                                   "word clips, a web experiment, and the coding and statistics of Sec. 12.4.")
    msub = p.add_subparsers(dest="mcgurk_command", metavar="ACTION", required=True)

    b = msub.add_parser("build", help="write the real and synthetic stimuli of a tuple file",
                        description="For each tuple (audio word, video word, McGurk word): a real stimulus (the video "
                                    "word's recorded video dubbed with the audio word) and a synthetic one (the video "
                                    "word's video synthesised by the model from its own audio, dubbed with the audio "
                                    "word), word onsets aligned, at every size, as H.264/AAC MP4, plus manifest.json.")
    b.add_argument("--model", metavar="DIR", help="trained model with a speech stage (not needed with --real-only)")
    b.add_argument("--corpus", metavar="DIR", help="corpus with word alignments to cut words from "
                                                   "(default: the model's corpus)")
    b.add_argument("--clips", metavar="DIR", help="folder of recorded words WORD.mp4 / WORD.wav (searched first)")
    b.add_argument("--tuples", required=True, metavar="FILE", help="tuple file (TOML), e.g. "
                                                                   "examples/mcgurk_grid_tuples.toml")
    b.add_argument("--out", required=True, metavar="STIMDIR", help="stimulus folder to write")
    b.add_argument("--sizes", default="72x75,361x289,720x576", metavar="WxH,...",
                   help="video sizes (default the thesis's 72x75,361x289,720x576)")
    b.add_argument("--fit", choices=["pad", "stretch"], default="pad",
                   help="pad: keep the aspect ratio on black (default); stretch: fill the size")
    b.add_argument("--context", type=float, default=0.1, metavar="S", help="context kept either side of a word "
                                                                           "(default 0.1 s)")
    b.add_argument("--lead-in", type=float, default=0.3, metavar="S", help="first frame held before the word "
                                                                           "(default 0.3 s)")
    b.add_argument("--tail", type=float, default=0.3, metavar="S", help="last frame held after it (default 0.3 s)")
    b.add_argument("--method", choices=["select", "regress", "hmcm", "sam"], default=None,
                   help="speech -> mouth (default select; hmcm is the thesis's; see hierface animate --help)")
    b.add_argument("--real-only", action="store_true", help="only the real stimuli (pilot-test the tuples)")
    b.add_argument("--json", action="store_true", help="print the manifest summary as JSON")
    b.set_defaults(func=_build)

    s = msub.add_parser("serve", help="run the experiment in the browser",
                        description="Serve the experiment (instructions, two practice clips, every stimulus in a "
                                    "random order per participant, the three end questions) and store every answer "
                                    "in an SQLite database as it is given. Binds to 127.0.0.1 unless --host says "
                                    "otherwise.")
    s.add_argument("stimdir", metavar="STIMDIR")
    s.add_argument("--db", required=True, metavar="FILE.sqlite", help="experiment database (created or resumed)")
    s.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    s.add_argument("--port", type=int, default=8000, help="port (default 8000; 0 = any free port)")
    s.add_argument("--admin-token", metavar="T", help="token for /admin (default: a new random one, printed)")
    s.set_defaults(func=_serve)

    a = msub.add_parser("analyse", help="code the responses and run the statistics of Sec. 12.4",
                        description="Code every response under 'Any Audio - Any McGurk' and 'Expected Audio - "
                                    "Expected McGurk - Other', count them per participant, per condition and per "
                                    "tuple, run the two-way repeated-measures ANOVA (type x size), tally the end "
                                    "questions; write results.json, coded_responses.csv, report.md and PNG figures.")
    a.add_argument("--db", required=True, metavar="FILE.sqlite")
    a.add_argument("--tuples", required=True, metavar="FILE")
    a.add_argument("--out", required=True, metavar="DIR")
    a.add_argument("--tuple-size", metavar="WxH", help="size for the per-tuple figures (default the largest)")
    a.add_argument("--no-plots", action="store_true")
    a.add_argument("--json", action="store_true", help="print the ANOVA and cell means as JSON")
    a.set_defaults(func=_analyse)


def _build(args: argparse.Namespace) -> int:
    from hierface.mcgurk.stimuli import build_stimuli, parse_sizes
    from hierface.io.files import check_output_dir
    from hierface.mcgurk.tuples import load_tuples

    check_output_dir(args.out)
    tuples = load_tuples(args.tuples)
    m = build_stimuli(tuples, args.out, model=args.model, corpus=args.corpus, clips=args.clips,
                      sizes=parse_sizes(args.sizes), context_s=args.context, lead_in_s=args.lead_in,
                      tail_s=args.tail, method=args.method, fit=args.fit, real_only=args.real_only,
                      progress=not getattr(args, "quiet", False))
    summary = {"out": args.out, "n_stimuli": len(m["stimuli"]), "n_examples": len(m["examples"]),
               "sizes": m["sizes"], "types": m["types"], "seconds": m["build_seconds"]}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"wrote {summary['n_stimuli']} stimuli ({', '.join(m['types'])} x {len(m['sizes'])} sizes x "
              f"{len(tuples)} tuples) and {summary['n_examples']} practice clips to {args.out}")
    return 0


def _serve(args: argparse.Namespace) -> int:
    from hierface.mcgurk.server import make_server

    server = make_server(args.stimdir, args.db, host=args.host, port=args.port, admin_token=args.admin_token)
    url = server.url
    print(f"McGurk experiment at {url}")
    print(f"admin page: {url}admin?token={server.admin_token}")
    print(f"export:     {url}admin/export.csv?token={server.admin_token}")
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print("warning: listening beyond this machine; anyone who can reach this address can take part",
              flush=True)
    print("press Ctrl-C to stop (every answer is already saved)", flush=True)
    server.run()
    return 0


def _analyse(args: argparse.Namespace) -> int:
    from hierface.mcgurk.analyse import analyse
    from hierface.io.files import check_output_dir
    from hierface.mcgurk.tuples import load_tuples

    check_output_dir(args.out)
    res = analyse(args.db, load_tuples(args.tuples), args.out, tuple_size=args.tuple_size, plots=not args.no_plots)
    if args.json:
        print(json.dumps({"anova": res["anova"], "cell_means": res["cell_means"], "types": res["types"],
                          "sizes": res["sizes"], "n_complete": res["n_complete"]}, indent=2))
    else:
        print(f"{res['n_participants']} participants ({res['n_complete']} complete); report in {args.out}/report.md")
        a = res["anova"].get("any")
        if a:
            for name, e in a.items():
                print(f"  {name}: {e['text']}")
        elif res["anova_note"]:
            print(f"  ANOVA not computed: {res['anova_note']}")
    return 0
