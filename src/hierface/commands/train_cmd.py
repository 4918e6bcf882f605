"""``hierface train``: build every node of a hierarchy from a corpus.

Later stages (speech models: ``--synth``, ``--states``) are meant to add
their own options here and their files into the same model directory,
recording themselves with :meth:`HierarchicalModel.add_stage`.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from hierface.cluster.dask_run import add_cluster_options
from hierface.speech.frontend import DEFAULT_FRONTEND, FRONTENDS, THESIS_FRONTEND

log = logging.getLogger("hierface")

#: files a hierarchy build writes; an existing directory holding only these (no manifest) is an unfinished build.
_OWN_NAMES = {"nodes", "lut", "params", "params.npz", "manifest.json", "speech", "semantics.json"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train", help="build a hierarchical model (every node's shape, appearance, colour models, LUTs) from a corpus",
        description="Build every node of a hierarchy from a corpus: per node a shape model, a luminance "
                    "appearance model, luminance/hue/saturation PCA models and (child nodes) a colour look-up "
                    "table; every training frame is encoded into per-node parameters. Textures are streamed in "
                    "chunks, so memory does not grow with the corpus apart from the per-frame parameters.")
    p.add_argument("corpus", metavar="CORPUS", help="corpus directory (from `hierface corpus build`)")
    p.add_argument("--hierarchy", default="model1", metavar="SPEC",
                   help="model1 (default), model2, or a hierarchy .toml file")
    p.add_argument("--out", required=True, metavar="MODEL", help="model directory to create")
    p.add_argument("--energy", type=float, metavar="P",
                   help="fraction of variance every model keeps (default: the node's spec value, else 0.98)")
    p.add_argument("--jobs", type=int, default=2, metavar="N", help="threads for the chunk PCAs (default 2)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the normalisation subsample (default 0)")
    p.add_argument("--observations", type=int, metavar="N",
                   help="train on the first N observations of the corpus only (default: all)")
    p.add_argument("--chunk-size", type=int, default=1000, metavar="N",
                   help="frames per chunk PCA, at most 1000 (default 1000)")
    p.add_argument("--merge-energy", type=float, default=0.99, metavar="P",
                   help="running PCAs are truncated to this energy after every eigenspace merge (default 0.99; "
                        "1 keeps everything: exact but slow)")
    p.add_argument("--max-components", type=int, default=800, metavar="K",
                   help="cap on every streamed texture PCA's size (default 800; 0 = no cap). Bounds memory and "
                        "time; a capped model may hold slightly less than --energy (see the summary)")
    p.add_argument("--subsample", type=int, default=500, metavar="N",
                   help="frames for the photometric normalisation mean (default 500)")
    p.add_argument("--no-lut", action="store_true", help="skip the colour look-up tables")
    p.add_argument("--synth", default="sam,hmcm,regress", metavar="LIST",
                   help="speech synthesisers for the speech node: any of sam, hmcm (the thesis's) and regress "
                        "(the trajectory regressor behind --method select/regress of animate), or none "
                        "(default: all three)")
    p.add_argument("--states", type=int, default=120, metavar="K",
                   help="HMM states of the HMCM and GMM clusters of the SAM (default 120, as in the thesis)")
    p.add_argument("--synth-energy", type=float, default=0.65, metavar="P",
                   help="appearance energy kept for clustering (default 0.65, Sec. 5.2.2)")
    p.add_argument("--speech-deltas", type=int, default=0, metavar="N",
                   help="append N orders of delta (regression) coefficients to the speech vectors (option; "
                        "0 = the thesis's per-frame MFCC; 1 improved held-out accuracy, docs/synthesis.md)")
    p.add_argument("--speech-frontend", default=DEFAULT_FRONTEND, choices=list(FRONTENDS), metavar="NAME",
                   help="how each recording's speech features are normalised: "
                        + "; ".join(f"{k}: {v}" for k, v in FRONTENDS.items())
                        + f" (default {DEFAULT_FRONTEND}; README: which to pick for which voice)")
    p.add_argument("--speech-mfcc", type=int, default=13, metavar="N",
                   help="cepstral coefficients per speech frame (default 13; at most 26)")
    p.add_argument("--regress-input", type=int, default=None, metavar="N",
                   help="what the trajectory regressor reads: N of the front end's normalised cepstra, or 0 for "
                        "the speech PCA that SAM and HMCM read (default 0: follows other voices and synthetic speech "
                        "best; 26 follows the training speaker's own voice about 1 %% better, docs/synthesis.md)")
    p.add_argument("--force", action="store_true", help="replace an existing, different model at --out")
    add_cluster_options(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_train)


def regress_input_options(regress_input: int | None, frontend: str | None = None) -> dict | None:
    """The regressor options of a ``--regress-input N`` flag (None when not given); one line for a bad N,
    or for cepstra asked of a warping ``frontend`` (its regressor always reads the speech PCA)."""
    from hierface.errors import HierfaceError
    from hierface.speech.frontend import uses_warp

    if regress_input is None:
        return None
    if not 0 <= regress_input <= 26:
        raise HierfaceError(f"--regress-input {regress_input}: give 0 (the speech PCA) or 1 to 26 cepstra")
    if regress_input and frontend is not None and uses_warp(frontend):
        raise HierfaceError(f"--regress-input {regress_input}: the {frontend} speech front end feeds the regressor "
                            "its speech PCA; for cepstra add --speech-frontend cmn (or cmvn)")
    return {"input_mfcc": int(regress_input)}


def _same_model(manifest: dict, spec_dict: dict, corpus_path: str, settings: dict) -> bool:
    return (manifest.get("spec") == spec_dict and manifest.get("corpus", {}).get("path") == corpus_path
            and manifest.get("settings") == settings)


def _train(args: argparse.Namespace) -> int:
    from hierface.cluster.budget import thread_budget

    # each of the --jobs threads gets cores // jobs BLAS/OpenMP threads (no oversubscription)
    with thread_budget(args.jobs):
        return _train_in_budget(args)


def _train_in_budget(args: argparse.Namespace) -> int:
    from hierface.corpus.store import Corpus
    from hierface.errors import HierfaceError, ModelFileError
    from hierface.hierarchy.build import TrainSettings, train_hierarchy
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.hierarchy.spec import load_spec
    from hierface.io.files import check_output_dir, read_json

    spec = load_spec(args.hierarchy)
    corpus = Corpus(args.corpus)
    settings = TrainSettings(
        energy=args.energy, chunk_size=args.chunk_size,
        merge_energy=None if args.merge_energy is not None and args.merge_energy >= 1 else args.merge_energy,
        max_components=args.max_components or None, subsample=args.subsample,
        observations=args.observations, seed=args.seed, luts=not args.no_lut,
    )
    settings.check()
    out = check_output_dir(args.out)
    if args.synth.strip() != "none" and any(n.animation == "speech" for n in spec.nodes):
        from hierface.corpus.precheck import check_corpus_for_speech

        check_corpus_for_speech(corpus)  # before hours of training, not after
    corpus_path = str(Path(corpus.root).resolve())
    if (out / "manifest.json").exists():
        try:
            manifest = read_json(out / "manifest.json")
        except HierfaceError:
            manifest = {}
        if not isinstance(manifest, dict):
            manifest = {}
        for key in ("spec", "corpus"):
            if not isinstance(manifest.get(key, {}), dict):
                manifest[key] = {}
        if _same_model(manifest, spec.to_dict(), corpus_path, settings.to_dict()) and not args.force:
            model = HierarchicalModel.load(out, check_stages=False)  # a damaged speech stage is retrained below
            print(f"{out}: hierarchy up to date ({spec.name} from {corpus_path})")
            _train_speech(model, args)
            _write_semantics(model, args)
            _print_summary(model, as_json=args.json)
            return 0
        if not args.force:
            raise ModelFileError(
                f"{out}: holds a different model ({manifest.get('spec', {}).get('name', '?')} from "
                f"{manifest.get('corpus', {}).get('path', '?')}); choose another --out or pass --force to replace it"
            )
        (out / "manifest.json").unlink()
    elif out.exists() and not out.is_dir():
        raise ModelFileError(f"{out}: exists and is not a directory; choose another --out")
    elif out.is_dir():
        foreign = [p.name for p in out.iterdir() if p.name not in _OWN_NAMES and not p.name.startswith(".")]
        if foreign and not args.force:
            raise ModelFileError(f"{out}: is a non-empty directory that is not a hierface model "
                                 f"(holds {', '.join(sorted(foreign)[:3])} ...); choose another --out")
    from hierface.cluster.dask_run import open_client

    with open_client(scheduler=args.scheduler, workers=args.workers) as client:
        model = train_hierarchy(corpus, spec, out, settings=settings, jobs=args.jobs, progress=not args.quiet,
                                client=client)
    from hierface.cluster.budget import release_free_heap

    release_free_heap()  # the hierarchy's freed texture models back to the OS before the speech stage
    t = model.manifest["timings"]
    print(f"trained {spec.name} into {out}: {len(spec.nodes)} nodes, {model.manifest['n_used']} of "
          f"{model.n_frames} frames, {t['total_s']:.1f} s")
    model = HierarchicalModel.load(out)
    _train_speech(model, args)
    _write_semantics(model, args)
    _print_summary(model, as_json=args.json)
    return 0


def _write_semantics(model, args: argparse.Namespace) -> None:
    """``MODEL/semantics.json`` (what the eye, brow and mouth modes do), so that animation never writes it."""
    from hierface.hierarchy.semantics import write_semantics

    sem, path = write_semantics(model)
    if not args.quiet:
        print(f"mode semantics: {len(sem.roles)} roles in {path.name}")


def _train_speech(model, args: argparse.Namespace) -> None:
    """The speech stage: speech model + SAM/HMCM for the speech node (skipped when up to date)."""
    from hierface.errors import HierfaceError
    from hierface.synthesis.stage import SPEECH_DIR, train_speech_stage

    methods = [m.strip() for m in args.synth.split(",") if m.strip() and m.strip() != "none"]
    from hierface.synthesis.pipeline import METHODS

    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise HierfaceError(f"--synth: unknown synthesiser(s) {bad}; use {', '.join(METHODS)} or none")
    if not methods or not any(n.animation == "speech" for n in model.spec.nodes):
        return
    if not 1 <= args.speech_mfcc <= 26:
        raise HierfaceError(f"--speech-mfcc {args.speech_mfcc}: give 1 to 26 (the 26 mel filters' cepstra)")
    regress_options = regress_input_options(getattr(args, "regress_input", None), args.speech_frontend)
    wanted = {"methods": methods, "n_states": args.states, "appearance_energy": args.synth_energy, "seed": args.seed,
              "speech_deltas": args.speech_deltas, "speech_frontend": args.speech_frontend,
              "speech_n_mfcc": args.speech_mfcc}
    # of a stage saved without them; the regressor's own settings (its input among them) are compared with
    # the saved regressor's below (_regressor_changes)
    defaults = {"speech_deltas": 0, "speech_frontend": THESIS_FRONTEND, "speech_n_mfcc": 13}
    done = model.manifest.get("stages", {}).get("speech")
    if done and all((sorted(done.get(k, [])) == sorted(v)) if k == "methods" else
                    done.get(k, defaults.get(k)) == v for k, v in wanted.items()
                    if k != "n_states") and \
            done.get("requested_states", done.get("n_states")) == args.states:
        speech_dir = Path(model.root) / SPEECH_DIR
        stage_files = [speech_dir / f"{m}.npz" for m in methods] + [speech_dir / "synth.json"]
        if model.stage_intact("speech") and all(f.exists() for f in stage_files):
            changed = _regressor_changes(speech_dir / "regress.npz", regress_options, args) if "regress" in methods \
                else []
            if not changed:
                print("speech synthesisers up to date")
                return
            print(f"speech synthesisers: the regressor was fitted with other settings ({'; '.join(changed)}); "
                  "retraining them")
        else:
            print("speech synthesisers: files damaged or from an interrupted run; retraining them")
    elif done and (saved_frontend := done.get("speech_frontend", THESIS_FRONTEND)) != args.speech_frontend:
        # e.g. a model trained before vtln became the default: say why minutes of work start again
        print(f"speech synthesisers: trained with the {saved_frontend} speech front end, this command fits "
              f"{args.speech_frontend} (--speech-frontend); retraining them")
    say = None if args.quiet else (lambda m: print(m, flush=True))
    synth = train_speech_stage(model, methods=methods, n_states=args.states, n_clusters=args.states,
                               appearance_energy=args.synth_energy, speech_deltas=args.speech_deltas,
                               speech_frontend=args.speech_frontend, speech_n_mfcc=args.speech_mfcc,
                               regress_options=regress_options, seed=args.seed, progress=say)
    model.manifest["stages"]["speech"]["requested_states"] = args.states
    model.add_stage("speech", model.manifest["stages"]["speech"])
    print(f"trained {', '.join(m.upper() for m in methods)} on {synth.settings['n_observations']} observations "
          f"({synth.settings['speech_components']} speech components, {synth.settings['n_states']} states) "
          f"in {sum(synth.settings['timings'].values()):.0f} s")


def _regressor_changes(saved_path: Path, regress_options: dict | None, args: argparse.Namespace) -> list[str]:
    """How the saved regressor's settings differ from the one this command would fit (e.g. after an
    upgrade changed a default): ``[]`` when they are the same."""
    from hierface.synthesis.pipeline import make_regressor, regressor_input_mfcc
    from hierface.synthesis.regress import changed_hyperparameters, saved_hyperparameters

    cepstra = regressor_input_mfcc(args.speech_frontend, regress_options) > 0
    wanted = make_regressor(regress_options, cepstra=cepstra, speech_deltas=args.speech_deltas,
                            seed=args.seed).hyperparameters()
    return changed_hyperparameters(saved_hyperparameters(saved_path), wanted)


def _print_summary(model, *, as_json: bool) -> None:
    rows = model.summary()
    if as_json:
        print(json.dumps({"nodes": rows, "timings": model.manifest.get("timings", {})}, indent=2))
        return
    head = f"{'node':<14} {'parent':<14} {'points':>6} {'pixels':>6} {'shape':>5} {'grey':>5} {'app':>5} " \
           f"{'lum':>5} {'hue':>5} {'sat':>5} lut"
    print(head)
    for r in rows:
        print(f"{r['node']:<14} {r['parent']:<14} {r['points']:>6} {r['pixels']:>6} {r['shape']:>5} {r['grey']:>5} "
              f"{r['app']:>5} {r['lum']:>5} {r['hue']:>5} {r['sat']:>5} {'yes' if r['lut'] else '-'}")
