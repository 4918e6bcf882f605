"""``hierface evaluate``: objective errors of visual speech synthesis (thesis Ch. 11)."""

from __future__ import annotations

import argparse

from hierface.speech.frontend import DEFAULT_FRONTEND, FRONTENDS

DEFAULT_METHODS = "select,regress,hmcm,sam,hmcm_hybrid,nearest_frame,mean_mouth,mismatched_audio"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate", help="leave-out / held-out errors of SAM, HMCM and baselines against real frames",
        description="Cross-validate the speech synthesisers on a corpus (train a hierarchy on it, hold "
                    "observations out, synthesise them from their speech, compare with their own encoded "
                    "parameters), or evaluate a trained model on another recording (--model, --test-corpus). "
                    "Writes DIR/metrics.json, per_observation.csv, report.md and plots.")
    p.add_argument("corpus", nargs="?", metavar="CORPUS", help="corpus to cross-validate on")
    p.add_argument("--hierarchy", default="model2", help="model1, model2 or a spec file (default model2)")
    p.add_argument("--model", metavar="MODEL", help="use this trained model instead of training one")
    p.add_argument("--test-corpus", metavar="CORPUS2", help="held-out recording (needs --model with speech stage)")
    p.add_argument("--method", default=DEFAULT_METHODS,
                   help=f"comma-separated (default: {DEFAULT_METHODS}); mismatched_audio drives the first "
                        "speech-driven method listed with another observation's speech")
    p.add_argument("--folds", default="10", help="'loo' or a number of folds by observation (default 10)")
    p.add_argument("--max-folds", type=int, help="run only the first N folds (quicker estimate)")
    p.add_argument("--states", type=int, default=120, help="HMM states / GMM clusters (default 120)")
    p.add_argument("--energy", type=float, default=0.65, help="appearance energy for clustering (default 0.65)")
    p.add_argument("--face-hmcm", action="store_true", help="also evaluate an HMCM on the face node (11.3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--speech-deltas", type=int, default=0, metavar="N",
                   help="cross-validation: append N orders of delta speech features (option; 0 = thesis). "
                        "Held-out evaluation uses the model's own setting")
    p.add_argument("--regress-input", type=int, default=0, metavar="N",
                   help="cross-validation: the trajectory regressor reads N of the front end's normalised "
                        "cepstra (0 = the speech PCA, as hierface train fits by default). Held-out evaluation "
                        "uses the model's own regressor")
    p.add_argument("--speech-frontend", default=DEFAULT_FRONTEND, choices=list(FRONTENDS), metavar="NAME",
                   help=f"cross-validation: the speech front end each fold fits ({', '.join(FRONTENDS)}; default "
                        f"{DEFAULT_FRONTEND}, as hierface train). Held-out evaluation uses the model's own")
    p.add_argument("--other-speakers", metavar="CORPUS3",
                   help="a corpus of other people speaking (needs --model): each clip's own speech drives the "
                        "model and its predicted mouth opening is correlated with the opening in that clip's "
                        "video and in the other clips' videos (metrics.json: other_speakers)")
    p.add_argument("--out", required=True, metavar="DIR")
    p.set_defaults(func=_run)


def _fit_options(args: argparse.Namespace) -> dict | None:
    """What cross-validation refits the speech stage with beyond the defaults (``--speech-deltas``,
    ``--speech-frontend``, ``--regress-input``)."""
    from hierface.commands.train_cmd import regress_input_options

    options: dict = {}
    if args.speech_deltas:
        options["speech_deltas"] = args.speech_deltas
    if args.speech_frontend != DEFAULT_FRONTEND:
        options["speech_frontend"] = args.speech_frontend
    if args.regress_input:  # 0 is the default regressor
        options["regress_options"] = regress_input_options(args.regress_input, args.speech_frontend)
    return options or None


def _run(args: argparse.Namespace) -> int:
    import logging

    from hierface.corpus.store import Corpus
    from hierface.errors import HierfaceError
    from hierface.evaluation.report import markdown_table, write_evaluation
    from hierface.evaluation.speech_eval import BASELINES, VARIANTS, NodeGeometry, cross_validate, held_out
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.io.files import check_output_dir
    from hierface.synthesis.stage import speech_node

    log = logging.getLogger("hierface")
    methods = [m.strip() for m in args.method.split(",") if m.strip()]
    bad = [m for m in methods if m not in VARIANTS and m not in BASELINES]
    if bad:
        raise HierfaceError(f"unknown method(s) {bad}; choose from {', '.join(list(VARIANTS) + list(BASELINES))}")
    folds = parse_folds(args.folds)
    driven = [m for m in methods if m in VARIANTS]
    mismatch = driven[0] if driven else "hmcm"
    out = check_output_dir(args.out)
    say = (lambda msg: log.info(msg)) if not args.quiet else None

    if args.test_corpus:
        if not args.model:
            raise HierfaceError("--test-corpus needs --model (a trained model with its speech synthesisers)")
        model = HierarchicalModel.load(args.model)
        node = speech_node(model)
        result = held_out(model, Corpus(args.test_corpus), node=node, methods=methods, progress=say,
                          show_bars=not args.quiet, mismatch_method=mismatch)
    else:
        if not args.corpus:
            raise HierfaceError("give a CORPUS to cross-validate on, or --model with --test-corpus")
        corpus = Corpus(args.corpus)
        if args.model:
            model = HierarchicalModel.load(args.model)
        else:
            from hierface.hierarchy.build import train_hierarchy

            model_dir = out / "model"
            model = train_hierarchy_for_eval(train_hierarchy, corpus, args.hierarchy, model_dir, args)
        node = speech_node(model)
        result = cross_validate(model, corpus, node=node, methods=methods, folds=folds, n_states=args.states,
                                n_clusters=args.states, appearance_energy=args.energy, seed=args.seed,
                                progress=say, max_folds=args.max_folds, mismatch_method=mismatch,
                                fit_options=_fit_options(args))
    geom = NodeGeometry(model.node_model(node), tuple(model.spec.node(node).landmarks))
    extra = {}
    if args.face_hmcm and not args.test_corpus:
        root = model.spec.root.name
        face = cross_validate(model, corpus, node=root, methods=["hmcm", "mean_mouth"], folds=folds,
                              n_states=args.states, n_clusters=args.states, appearance_energy=args.energy,
                              seed=args.seed, progress=say, max_folds=args.max_folds, keep_tracks=0,
                              focus=tuple(range(48, 68)))
        extra["face_hmcm"] = face.summary()
        extra["face_hmcm_note"] = ("HMCM trained on the face (root) node's parameters; shape metrics on the "
                                   "mouth landmarks 48-67 of the decoded face shape; luminance over the whole face")
    if args.other_speakers:
        extra["other_speakers"] = _other_speakers(args, model, driven)
    doc = write_evaluation(result, out, geom=geom, extra=extra)
    print(markdown_table({k: v for k, v in doc.items() if isinstance(v, dict) and "n_observations" in v}))
    print(f"wrote {out / 'metrics.json'}")
    return 0


def _other_speakers(args: argparse.Namespace, model, methods: list[str]) -> dict:
    """Mouth-opening r of each driven method on a corpus of other speakers (see docs/speech.md)."""
    from hierface.corpus.store import Corpus
    from hierface.errors import HierfaceError
    from hierface.evaluation.speech_eval import VARIANTS
    from hierface.evaluation.voices import cross_speaker
    from hierface.synthesis.stage import load_speech_stage

    if not args.model:
        raise HierfaceError("--other-speakers needs --model (a trained model with its speech synthesisers)")
    synth = load_speech_stage(model)
    corpus = Corpus(args.other_speakers)
    out = {"corpus": str(corpus.root), "speech_frontend": synth.speech_model.frontend}
    for m in methods:
        if VARIANTS[m][0] not in synth.synths:
            continue
        res = cross_speaker(model, synth, corpus, method=m)
        out[m] = {k: v for k, v in res.items() if k != "predicted"}
        print(f"other speakers, {m}: mouth-opening r {res['mean_own']:.3f} (lowest {res['min_own']:.3f}), "
              f"{res['mean_mismatched']:.3f} against mismatched videos")
    return out


def parse_folds(text: str) -> str | int:
    """``--folds``: ``"loo"`` or a whole number of folds >= 2."""
    from hierface.errors import HierfaceError

    if text == "loo":
        return text
    try:
        folds = int(text)
    except ValueError:
        folds = 0
    if folds < 2:
        raise HierfaceError(f"--folds {text!r}: give 'loo' (leave one observation out) or a whole number of "
                            "folds >= 2, e.g. --folds 10")
    return folds


def train_hierarchy_for_eval(train_hierarchy, corpus, hierarchy, model_dir, args):
    """Train (or reuse) the hierarchy the evaluation measures in."""
    from hierface.hierarchy.model import HierarchicalModel

    from hierface.hierarchy.spec import load_spec

    if (model_dir / "manifest.json").exists():
        return HierarchicalModel.load(model_dir)
    train_hierarchy(corpus, load_spec(hierarchy), model_dir, progress=not args.quiet)
    return HierarchicalModel.load(model_dir)
