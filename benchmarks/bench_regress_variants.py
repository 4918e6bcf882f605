"""Trajectory-regressor variants side by side: own voice (dev, cross-validation) and other voices.

For each named variant of the regressor that ``hierface train`` fits (``REGRESS_DEFAULTS`` with some
options changed, :data:`VARIANTS`), on a model2 trained on GRID s1 ``train``:

* ``dev`` -- the speech stage's regressor refitted on all of ``train`` (in memory; the model's
  hierarchy and saved stage are not touched) and scored on the 20 ``dev`` clips as ``hierface
  evaluate`` scores them: shape and luminance RMS as ratios to the same run's ``mean_mouth``,
  mouth-opening r, for ``regress`` and ``select``;
* ``cv`` -- the first ``--max-folds`` of ``--folds`` folds over ``train``'s sentences (the folds of
  ``hierface evaluate --folds``), the regressor refitted on each fold's training part: the same
  figures for ``regress``;
* ``voices`` -- that refitted stage driven by the five ``grid_other`` speakers' own sentences and by
  espeak-ng speech of the ``dev`` transcripts (``benchmarks/bench_voices.py``'s measures): mean
  mouth-opening r for ``select`` and ``regress``;
* ``truth`` (``--truth``) -- a measure with ground truth that nothing is tuned on: the built-in
  synthetic speaker (``--truth-minutes`` of espeak-ng speech, seed ``--truth-seed``; the generator
  knows its true mouth opening), tracked with dlib and a model2 (``--truth-hierarchy``) trained on it
  (built once under ``WORK/truth_speaker_s{seed}_{minutes}min`` and reused), then ``--truth-folds``-fold
  cross-validation over its clips: the regressor refitted on each fold's training clips, and each
  held-out clip's speech drives ``regress`` and ``select``; mean and median r of the synthesised
  inner-lip height against the generator's (``truth_opening_correlation``, what ``make demo``
  reports on its three held-out sentences).

Only the regressor is refitted (no SAM or HMCM), so a variant costs one fit on ``train`` and one per
fold. From a fresh clone, after ``benchmarks/bench_visual_speech.py`` has built ``bench_work/``::

    .venv/bin/python benchmarks/bench_regress_variants.py --variants speech_pca,mfcc13_alpha30 --max-folds 3
    .venv/bin/python benchmarks/bench_regress_variants.py --variants speech_pca,mfcc13_alpha30 --truth \
        --skip-dev --skip-cv --json benchmarks/results/regress_variants_truth.json
    # make demo's speaker (1.5 min, seed 0, model1) and speech stage, 4-fold CV; then its own split
    .venv/bin/python benchmarks/bench_regress_variants.py --variants speech_pca_deltas,mfcc13_alpha30_deltas \
        --truth --truth-minutes 1.5 --truth-seed 0 --truth-hierarchy model1 --skip-dev --skip-cv \
        --json benchmarks/results/regress_variants_truth_demo.json
    .venv/bin/python benchmarks/bench_regress_variants.py --truth --truth-minutes 1.5 --truth-seed 0 \
        --truth-hierarchy model1 --truth-holdout 3 --skip-dev --skip-cv \
        --variants speech_pca_deltas,speech_pca_deltas_seed1,speech_pca_deltas_seed2,mfcc13_alpha30_deltas,mfcc13_alpha30_deltas_seed1,mfcc13_alpha30_deltas_seed2 \
        --json benchmarks/results/regress_variants_truth_demo_split.json

Prints a table and writes ``benchmarks/results/regress_variants.json`` (``--json``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

from bench_visual_speech import _commit, _cpu  # noqa: E402  (a sibling script: benchmarks/ is on sys.path)
from bench_voices import _jsonable, dev_observations, voice_corpora  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

#: The regressor ``hierface train`` fits (``REGRESS_DEFAULTS``): the speech PCA, scikit-learn's L2
#: penalty 0.01, written out so that a run names what it compared against. The variants below are
#: changes of it.
SPEECH_PCA = {"input_mfcc": 0, "mlp_alpha": 0.01}

#: Named variants: options of :class:`hierface.synthesis.regress.TrajectoryRegressor` over
#: ``REGRESS_DEFAULTS`` (``default``: today's, whatever it is), plus ``seed`` and ``speech_deltas`` (the
#: stage's; the ``*_deltas`` variants are trained as ``make demo`` trains) and ``blend_hmcm``
#: (:class:`BlendedStage`).
VARIANTS: dict[str, dict] = {
    "default": {},
    "speech_pca": SPEECH_PCA,
    "speech_pca_seed1": {**SPEECH_PCA, "seed": 1},
    "mfcc13": {**SPEECH_PCA, "input_mfcc": 13},
    "mfcc16": {**SPEECH_PCA, "input_mfcc": 16},
    "mfcc20": {**SPEECH_PCA, "input_mfcc": 20},
    "cepstra26": {**SPEECH_PCA, "input_mfcc": 26},
    "mlp_alpha10": {**SPEECH_PCA, "mlp_alpha": 10.0},
    "mlp_alpha30": {**SPEECH_PCA, "mlp_alpha": 30.0},
    "mlp_alpha30_seed1": {**SPEECH_PCA, "mlp_alpha": 30.0, "seed": 1},
    "mlp_alpha100": {**SPEECH_PCA, "mlp_alpha": 100.0},
    "alpha30_ensemble5": {**SPEECH_PCA, "mlp_alpha": 30.0, "n_ensemble": 5},
    "mfcc13_alpha30": {**SPEECH_PCA, "input_mfcc": 13, "mlp_alpha": 30.0},
    "speech_pca_deltas": {**SPEECH_PCA, "speech_deltas": 1},
    "mfcc13_alpha30_deltas": {**SPEECH_PCA, "input_mfcc": 13, "mlp_alpha": 30.0, "speech_deltas": 1},
    "speech_pca_deltas_seed1": {**SPEECH_PCA, "speech_deltas": 1, "seed": 1},
    "speech_pca_deltas_seed2": {**SPEECH_PCA, "speech_deltas": 1, "seed": 2},
    "mfcc13_alpha30_deltas_seed1": {**SPEECH_PCA, "input_mfcc": 13, "mlp_alpha": 30.0, "speech_deltas": 1, "seed": 1},
    "mfcc13_alpha30_deltas_seed2": {**SPEECH_PCA, "input_mfcc": 13, "mlp_alpha": 30.0, "speech_deltas": 1, "seed": 2},
    "mfcc13_alpha30_seed1": {**SPEECH_PCA, "input_mfcc": 13, "mlp_alpha": 30.0, "seed": 1},
    "mfcc13_alpha10": {**SPEECH_PCA, "input_mfcc": 13, "mlp_alpha": 10.0},
    "future32": {**SPEECH_PCA, "windows": ((8, 24), (12, 32), (16, 32))},
    "blend_hmcm10": {**SPEECH_PCA, "blend_hmcm": 0.1},
    "blend_hmcm20": {**SPEECH_PCA, "blend_hmcm": 0.2},
    "blend_hmcm30": {**SPEECH_PCA, "blend_hmcm": 0.3},
}


def split_variants(text: str) -> list[str]:
    """``--variants`` split at the commas outside ``{...}`` (a ``NAME=JSON`` variant has commas of its own)."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        depth += {"{": 1, "}": -1}.get(ch, 0)
        if ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return [p for p in (q.strip() for q in parts) if p]


def parse_variant(text: str) -> tuple[str, dict]:
    """``NAME`` of :data:`VARIANTS`, or ``NAME=JSON`` (options as a JSON object)."""
    name, eq, spec = text.partition("=")
    if eq:
        try:
            opts = json.loads(spec)
        except json.JSONDecodeError as exc:
            raise SystemExit(f"variant {name}: options are not a JSON object ({exc})")
        if not isinstance(opts, dict):
            raise SystemExit(f"variant {name}: options must be a JSON object, got {spec}")
        return name, opts
    if name not in VARIANTS:
        raise SystemExit(f"unknown variant {name!r}; choose from {', '.join(VARIANTS)} or give NAME=JSON")
    return name, VARIANTS[name]


def summarise(result, methods: list[str]) -> dict:
    """Mean shape / luminance RMS as ratios to ``mean_mouth``, and mean opening r, per method."""
    s = result.summary()
    base = s["mean_mouth"]
    out = {}
    for m in methods:
        if m not in s:
            continue
        out[m] = {"shape_ratio": s[m]["rms_shape_px"]["mean"] / base["rms_shape_px"]["mean"],
                  "luminance_ratio": s[m]["rms_luminance"]["mean"] / base["rms_luminance"]["mean"],
                  "rms_shape_px": s[m]["rms_shape_px"]["mean"], "rms_luminance": s[m]["rms_luminance"]["mean"],
                  "mouth_open_corr": s[m]["mouth_open_corr"]["mean"], "n": s[m]["n_observations"]}
    return out


class BlendedStage:
    """A speech stage whose regressed trajectory is ``(1 - w) regress + w hmcm`` (``select`` picks real
    mouths along that blend): the candidate "average of the regressor's and the HMCM's trajectories"."""

    def __init__(self, synth, weight: float) -> None:
        self.inner, self.weight = synth, float(weight)
        self.node, self.synths, self.speech_model = synth.node, synth.synths, synth.speech_model

    def predict(self, audio, audio_rate, *, method="regress", n_frames=None, **options):
        out = options.pop("output", None)
        if method == "select":
            method, out = "regress", "select"
        if method != "regress":
            return self.inner.predict(audio, audio_rate, method=method, n_frames=n_frames, **options)
        C = ((1.0 - self.weight) * self.inner.predict(audio, audio_rate, method="regress", n_frames=n_frames)
             + self.weight * self.inner.predict(audio, audio_rate, method="hmcm", n_frames=n_frames))
        return self.synths["regress"].select(C) if out == "select" else C


def fit_stage(train_obs, node: str, options: dict):
    """The speech stage with only the trajectory regressor, ``REGRESS_DEFAULTS`` updated by ``options``
    (``blend_hmcm`` = w: also the HMCM, and the trajectory blended with it, :class:`BlendedStage`;
    ``seed``, ``speech_deltas``: the stage's, :meth:`SpeechSynthesiser.fit`; ``make demo`` trains with
    ``speech_deltas`` 1)."""
    from hierface.synthesis.pipeline import REGRESS_DEFAULTS, SpeechSynthesiser

    opts = dict(options)
    blend = opts.pop("blend_hmcm", None)
    seed = int(opts.pop("seed", 0))
    deltas = int(opts.pop("speech_deltas", 0))
    key = (tuple(o.name for o in train_obs), json.dumps(opts, sort_keys=True, default=str), bool(blend), seed, deltas)
    if key not in _FITTED:  # blends of the same fit at other weights reuse it
        _FITTED[key] = SpeechSynthesiser.fit(train_obs, node=node, methods=["regress"] + (["hmcm"] if blend else []),
                                             seed=seed, speech_deltas=deltas,
                                             regress_options={**REGRESS_DEFAULTS, **opts})
    synth = _FITTED[key]
    return BlendedStage(synth, blend) if blend else synth


_FITTED: dict = {}


def run_variant(name: str, options: dict, *, model, node, train_obs, dev_obs, dev_silences, dev, other, folds,
                max_folds: int, skip_cv: bool, skip_dev: bool, skip_voices: bool) -> dict:
    from hierface.evaluation.speech_eval import EvaluationResult, NodeGeometry, corpus_silences, score_observations
    from hierface.evaluation.voices import cross_speaker, tts_against_speaker

    geom = NodeGeometry(model.node_model(node), tuple(model.spec.node(node).landmarks))
    row: dict = {"options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in options.items()}}
    t0 = time.process_time()
    if not skip_dev:
        synth = fit_stage(train_obs, node, options)
        reg = synth.synths["regress"]
        row["fit_cpu_s"] = round(time.process_time() - t0, 1)
        row["window"] = [int(reg.past_), int(reg.future_)]
        row["alpha"] = float(reg.alpha_)
        res = EvaluationResult()
        score_observations(geom, synth, dev_obs, methods=["regress", "select", "mean_mouth"], result=res,
                           silences=dev_silences)
        row["dev"] = summarise(res, ["regress", "select"])
        print(f"[{name}] dev: {json.dumps(row['dev'])}", flush=True)
    if not skip_dev and not skip_voices:
        row["voices"] = {}
        for m in ("select", "regress"):
            o = cross_speaker(model, synth, other, method=m)
            t = tts_against_speaker(model, synth, dev, method=m)
            row["voices"][m] = {"other_r": o["mean_own"], "other_min_r": o["min_own"],
                                "other_mismatched_r": o["mean_mismatched"], "tts_r": t["mean"],
                                "other_per_clip": o["own"]}
        brief = {m: {k: v for k, v in x.items() if k != "other_per_clip"} for m, x in row["voices"].items()}
        print(f"[{name}] voices: {json.dumps(brief)}", flush=True)

    if not skip_cv:
        by_name = {o.name: o for o in train_obs}
        cv = EvaluationResult()
        silences = corpus_silences(train_corpus_of(model))
        for k, test_names in enumerate(folds[:max_folds]):
            test = [by_name[n] for n in test_names]
            train = [o for n, o in by_name.items() if n not in set(test_names)]
            fold_synth = fit_stage(train, node, options)
            row.setdefault("cv_windows", []).append([int(fold_synth.synths["regress"].past_),
                                                     int(fold_synth.synths["regress"].future_)])
            score_observations(geom, fold_synth, test, methods=["regress", "mean_mouth"], result=cv,
                               silences=silences)
            print(f"[{name}] fold {k + 1}/{max_folds} done", flush=True)
        row["cv"] = summarise(cv, ["regress"])
        print(f"[{name}] cv: {json.dumps(row['cv'])}", flush=True)
    row["total_cpu_s"] = round(time.process_time() - t0, 1)
    return row


def truth_world(work: Path, *, minutes: float, seed: int, hierarchy: str = "model2", jobs: int = 2):
    """The synthetic speaker of ``--truth``: ``(model, corpus, observations of the speech node, true
    opening per clip)``, built under ``work`` on first use (speaker, dlib corpus, ``hierarchy``) and reused."""
    from hierface.corpus.build import build_corpus
    from hierface.corpus.store import Corpus
    from hierface.evaluation.speech_eval import synthetic_true_opening
    from hierface.hierarchy.build import train_hierarchy
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.hierarchy.spec import load_spec
    from hierface.synthesis.stage import node_observations, speech_node
    from hierface.synthspeaker.generate import generate_speaker

    root = work / f"truth_speaker_s{seed}_{minutes:g}min"
    speaker, corpus_dir, model_dir = root / "speaker", root / "corpus", root / hierarchy
    if not (speaker / "manifest.json").exists():
        print(f"[truth] generating a {minutes:g}-minute synthetic speaker (seed {seed}) in {speaker}", flush=True)
        generate_speaker(speaker, minutes=minutes, seed=seed, progress=False)
    if (corpus_dir / "manifest.json").exists():
        corpus = Corpus(corpus_dir)
    else:
        print(f"[truth] building its corpus in {corpus_dir}", flush=True)
        corpus = build_corpus(sorted((speaker / "clips").glob("*.mp4")), corpus_dir, align_dir=speaker / "clips",
                              jobs=jobs, progress=False).corpus
    if not (model_dir / "manifest.json").exists():
        print(f"[truth] training {hierarchy} on it in {model_dir}", flush=True)
        train_hierarchy(corpus, load_spec(hierarchy), model_dir, jobs=jobs, progress=False)
    model = HierarchicalModel.load(model_dir)
    node = speech_node(model)
    return model, corpus, node_observations(model, corpus, node), synthetic_true_opening(speaker)


def truth_splits(names: list[str], *, folds: int, holdout: int = 0, repeats: int = 1) -> list[list[str]]:
    """The held-out clips of each ``--truth`` split: ``folds`` folds; or (``holdout`` N > 0) the last N
    clips, as ``make demo`` holds them out, then ``repeats - 1`` more random sets of N (seeds 1, 2, ...)."""
    import numpy as np

    from hierface.evaluation.speech_eval import make_folds

    if not holdout:
        return make_folds(names, folds, seed=0)
    out = [names[-holdout:]]
    for k in range(1, max(1, repeats)):
        pick = np.random.default_rng(k).choice(len(names), size=holdout, replace=False)
        out.append([names[i] for i in sorted(pick)])
    return out


def run_truth(name: str, options: dict, world, *, folds: int, holdout: int = 0, repeats: int = 1) -> dict:
    """``--truth``: per held-out synthetic clip, r of ``regress`` and ``select`` against the true opening
    (``holdout`` N > 0: instead of the folds, ``repeats`` splits of N held-out clips, the first the last N
    clips, as ``make demo`` does; :func:`truth_splits`). With repeats, ``split_means`` holds each split's
    mean r and ``mean_r``/``median_r`` are over every (split, clip) pair."""
    import numpy as np

    from hierface.evaluation.speech_eval import truth_opening_correlation

    from hierface.synthesis.stage import speech_node

    model, corpus, obs, true = world
    node = speech_node(model)
    per: dict[str, list[dict[str, float]]] = {"regress": [], "select": []}
    splits = truth_splits([o.name for o in obs], folds=folds, holdout=holdout, repeats=repeats)
    for k, fold in enumerate(splits):
        held = set(fold)
        synth = fit_stage([o for o in obs if o.name not in held], node, options)
        for m in per:
            per[m].append(truth_opening_correlation(model, synth, corpus, true, method=m, names=fold)["per_observation"])
        print(f"[{name}] truth split {k + 1}/{len(splits)} done", flush=True)
    out = {}
    for m, split_rs in per.items():
        r = np.array([v for rs in split_rs for v in rs.values()], float)
        out[m] = {"mean_r": float(np.nanmean(r)), "median_r": float(np.nanmedian(r)), "n": int(np.isfinite(r).sum())}
        if holdout and len(split_rs) > 1:
            out[m]["split_means"] = [float(np.nanmean(list(rs.values()))) for rs in split_rs]
            out[m]["per_split"] = split_rs
        else:
            out[m]["per_clip"] = {k: v for rs in split_rs for k, v in rs.items()}
    print(f"[{name}] truth: " + json.dumps({m: {k: v for k, v in d.items() if k != 'per_clip'} for m, d in out.items()}),
          flush=True)
    return out


_CORPUS = {}


def train_corpus_of(model):
    from hierface.synthesis.stage import model_corpus

    if "train" not in _CORPUS:
        _CORPUS["train"] = model_corpus(model, _CORPUS.get("path"))
    return _CORPUS["train"]


def table(rows: dict) -> str:
    head = ("| variant | window | dev regress shape / lum / r | dev select shape / lum / r | CV regress shape / lum / r "
            "| other select r | other regress r | espeak select r | espeak regress r |")
    lines = [head, "|---" * 9 + "|"]

    def trio(d):
        return f"{d['shape_ratio']:.3f} / {d['luminance_ratio']:.3f} / {d['mouth_open_corr']:.3f}" if d else "-"

    for name, r in rows.items():
        v = r.get("voices", {})
        w = r.get("window") or (r.get("cv_windows") or [["?", "?"]])[0]
        lines.append(f"| {name} | -{w[0]}..+{w[1]} | {trio(r.get('dev', {}).get('regress'))} | "
                     f"{trio(r.get('dev', {}).get('select'))} | {trio(r.get('cv', {}).get('regress'))} | "
                     + " | ".join(f"{v[m][k]:.3f}" if m in v else "-" for k in ("other_r", "tts_r")
                                  for m in ("select", "regress")) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default=str(ROOT / "bench_work" / "m2"), help="model2 trained on GRID s1 train")
    ap.add_argument("--train-corpus", help="its training corpus, if it has moved")
    ap.add_argument("--work", default=str(ROOT / "bench_work"), help="where the dev and grid_other corpora go (reused)")
    ap.add_argument("--variants", default="default", help="comma-separated NAME or NAME=JSON (see VARIANTS)")
    ap.add_argument("--folds", type=int, default=10)
    ap.add_argument("--max-folds", type=int, default=3)
    ap.add_argument("--skip-cv", action="store_true", help="no cross-validation")
    ap.add_argument("--skip-dev", action="store_true", help="no fit on all of train (no dev and no voices figures)")
    ap.add_argument("--skip-voices", action="store_true", help="no grid_other and espeak-ng figures")
    ap.add_argument("--truth", action="store_true", help="also the synthetic speaker's true opening (see above)")
    ap.add_argument("--truth-minutes", type=float, default=3.0)
    ap.add_argument("--truth-seed", type=int, default=5)
    ap.add_argument("--truth-folds", type=int, default=4)
    ap.add_argument("--truth-hierarchy", default="model2", help="model1 is what `make demo` trains")
    ap.add_argument("--truth-holdout", type=int, default=0, metavar="N",
                    help="instead of the folds, hold out the last N clips (make demo: 3)")
    ap.add_argument("--truth-repeats", type=int, default=1, metavar="K",
                    help="with --truth-holdout: K splits, the demo's and K-1 random sets of N clips")
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "regress_variants.json"))
    args = ap.parse_args()

    from hierface.evaluation.speech_eval import corpus_silences, make_folds
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.synthesis.stage import node_observations, speech_node

    variants = [parse_variant(v) for v in split_variants(args.variants)]
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    log = work / "bench_regress_variants.log"
    other, dev = voice_corpora(work, log)
    model = HierarchicalModel.load(args.model)
    node = speech_node(model)
    _CORPUS["path"] = args.train_corpus
    train_obs = node_observations(model, train_corpus_of(model), node)
    dev_obs = dev_observations(model, dev, node)
    folds = make_folds([o.name for o in train_obs], args.folds, seed=0)
    results = {"host": {"cpu": _cpu(), "python": platform.python_version(), "load": os.getloadavg()},
               "commit": _commit(), "date": time.strftime("%Y-%m-%d %H:%M"), "model": str(args.model),
               "command": "benchmarks/bench_regress_variants.py " + " ".join(sys.argv[1:]), "variants": {}}
    dest = Path(args.json)
    dest.parent.mkdir(parents=True, exist_ok=True)
    world = truth_world(work, minutes=args.truth_minutes, seed=args.truth_seed,
                        hierarchy=args.truth_hierarchy) if args.truth else None
    if world is not None:
        results["truth"] = {"minutes": args.truth_minutes, "seed": args.truth_seed, "folds": args.truth_folds,
                            "holdout": args.truth_holdout, "repeats": args.truth_repeats,
                            "hierarchy": args.truth_hierarchy, "clips": len(world[2])}
    for name, opts in variants:
        results["variants"][name] = run_variant(name, opts, model=model, node=node, train_obs=train_obs,
                                                dev_obs=dev_obs, dev_silences=corpus_silences(dev), dev=dev,
                                                other=other, folds=folds, max_folds=args.max_folds,
                                                skip_cv=args.skip_cv, skip_dev=args.skip_dev,
                                                skip_voices=args.skip_voices)
        if world is not None:
            results["variants"][name]["truth"] = run_truth(name, opts, world, folds=args.truth_folds,
                                                           holdout=args.truth_holdout, repeats=args.truth_repeats)
        results["host"]["load_end"] = os.getloadavg()
        dest.write_text(json.dumps(results, indent=2, default=_jsonable) + "\n", encoding="utf-8")
    print("\n" + table(results["variants"]))
    print(f"\nwrote {dest}")


if __name__ == "__main__":
    main()
