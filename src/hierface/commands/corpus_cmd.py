"""``hierface corpus build | info | show``."""

from __future__ import annotations

import argparse
import json
import logging

from hierface.cluster.dask_run import add_cluster_options

log = logging.getLogger("hierface")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("corpus", help="build and inspect a corpus (video clips -> frames, landmarks, audio, observations)",
                       description="Build and inspect a corpus: a recorded speaker's frames, 68 landmarks per frame, "
                                   "mono audio and observations (sentences).")
    csub = p.add_subparsers(dest="corpus_command", metavar="ACTION", required=True)

    b = csub.add_parser("build", help="landmark video clips into a corpus directory",
                        description="Check the inputs, decode every frame, landmark it, extract the mono audio and "
                                    "write a corpus directory. One observation per clip, named by file stem; clips "
                                    "longer than 20 s are cut into utterances at pauses (--split). Resumable: run the "
                                    "same command again after an interruption; a finished corpus is not rebuilt.")
    b.add_argument("videos", nargs="+", metavar="VIDEO", help="input video clips (any format FFmpeg reads)")
    b.add_argument("--out", required=True, metavar="DIR", help="corpus directory to create")
    b.add_argument("--align-dir", metavar="DIR", help="folder with GRID-style STEM.align word alignments")
    b.add_argument("--landmarker", choices=["dlib", "dsm"], default="dlib",
                   help="dlib: pretrained 68-point detector, tracked (default); dsm: the thesis's downhill-simplex "
                        "tracker (refines dlib's output, or tracks alone from --seed-landmarks)")
    b.add_argument("--seed-landmarks", metavar="FILE", help="labelled frames for --landmarker dsm: a landmark CSV "
                   "(frame,x0,y0,...,x67,y67) or a folder of FRAME.pts files")
    b.add_argument("--jobs", type=int, default=2, metavar="N", help="worker processes (default 2)")
    b.add_argument("--store-frames", action="store_true", help="also store all decoded frames (large)")
    add_cluster_options(b)
    b.add_argument("--redetect-every", type=int, default=25, metavar="N",
                   help="run the face detector at least every N frames (default 25)")
    b.add_argument("--upsample", type=int, default=0, metavar="N", help="face detector upsampling for small faces")
    b.add_argument("--split", default="auto", metavar="auto|none|SECONDS",
                   help="how clips become observations: auto (default) cuts clips longer than 20 s at the pauses "
                        "of their speech; none keeps one observation per clip; SECONDS cuts about every SECONDS s")
    b.add_argument("--dsm-r", type=int, metavar="R", help="DSM: patch size r for every region (default: Table 4.1)")
    b.add_argument("--dsm-k", type=int, metavar="K", help="DSM: k-means starts for every region (default: Table 4.1)")
    b.add_argument("--dsm-patch-step", type=int, default=2, metavar="S",
                   help="DSM: sample every S-th pixel of each r x r patch (default 2; 1 = every pixel, slower)")
    b.set_defaults(func=_build)

    i = csub.add_parser("info", help="summarise a corpus", description="Summarise a corpus directory.")
    i.add_argument("corpus", metavar="DIR")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.set_defaults(func=_info)

    s = csub.add_parser("show", help="draw a frame with its numbered landmarks",
                        description="Write one corpus frame, upscaled, with its 68 landmarks numbered, to a PNG.")
    s.add_argument("corpus", metavar="DIR")
    s.add_argument("--frame", type=int, required=True, metavar="N", help="global frame index")
    s.add_argument("--out", required=True, metavar="PNG")
    s.add_argument("--scale", type=int, default=3, help="upscaling factor (default 3)")
    s.set_defaults(func=_show)

    e = csub.add_parser("export-landmarks", help="write landmarks as CSV or iBUG .pts files",
                        description="Write a corpus's landmarks as the landmark CSV (frame,x0,y0,...,x67,y67; "
                                    "0-based pixels) or as a folder of iBUG .pts files (1-based, 300-W convention) "
                                    "named by frame index. Frames without a face are left out.")
    e.add_argument("corpus", metavar="DIR")
    e.add_argument("--out", required=True, metavar="PATH", help="CSV file, or folder for --format pts")
    e.add_argument("--format", choices=["csv", "pts"], default="csv")
    e.add_argument("--frames", metavar="RANGES", help="e.g. 0-99,150 (default: all)")
    e.set_defaults(func=_export)

    m = csub.add_parser("import-landmarks", help="replace landmarks of some frames with corrected ones",
                        description="Read a landmark CSV or a folder of FRAME.pts files and replace those frames' "
                                    "landmarks (hand corrections, Sec. 4.3.2). The edit is recorded in the manifest.")
    m.add_argument("corpus", metavar="DIR")
    m.add_argument("source", metavar="FILE_OR_DIR")
    m.set_defaults(func=_import)


def _build(args: argparse.Namespace) -> int:
    from hierface.cluster.budget import thread_budget
    from hierface.corpus.build import build_corpus

    with thread_budget(args.jobs):
        return _build_in_budget(args, build_corpus)


def _build_in_budget(args: argparse.Namespace, build_corpus) -> int:
    from hierface.cluster.dask_run import open_client

    with open_client(scheduler=args.scheduler, workers=args.workers) as client:
        return _build_with(args, build_corpus, client)


def _build_with(args: argparse.Namespace, build_corpus, client) -> int:
    report = build_corpus(
        args.videos, args.out, align_dir=args.align_dir, landmarker=args.landmarker, jobs=args.jobs,
        seed_landmarks=args.seed_landmarks, store_frames=args.store_frames,
        redetect_every=args.redetect_every, upsample=args.upsample, progress=not args.quiet, split=args.split,
        dsm_options={k: v for k, v in (("r", args.dsm_r), ("k", args.dsm_k), ("patch_step", args.dsm_patch_step))
                     if v is not None} if args.landmarker == "dsm" else None,
        client=client,
    )
    info = report.corpus.info()
    if report.did_work:
        print(f"built {args.out}: {info['n_observations']} observations, {info['n_frames']} frames "
              f"({info['duration_s']:.1f} s) in {report.seconds:.1f} s; "
              f"{info['n_frames_without_face']} frame(s) without a face")
    else:
        print(f"{args.out} is up to date ({info['n_frames']} frames); nothing to do")
    return 0


def _info(args: argparse.Namespace) -> int:
    from hierface.corpus.store import Corpus

    info = Corpus(args.corpus).info()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"corpus        {info['path']}")
    print(f"observations  {info['n_observations']} ({info['n_observations_with_transcript']} with transcript)")
    print(f"frames        {info['n_frames']} at {info['fps']:g} fps ({info['duration_s']:.1f} s), "
          f"{info['frame_size'][0]}x{info['frame_size'][1]}")
    print(f"audio         {info['audio_sample_rate']} Hz mono, {info['n_audio_samples']} samples")
    print(f"landmarks     {info['landmark_scheme']} by {info['landmarker'].get('landmarker')}, "
          f"mean confidence {info['mean_confidence']:.2f}")
    print(f"no face       {info['n_frames_without_face']} frame(s); several faces: {info['n_frames_multiple_faces']}")
    reasons = ", ".join(f"{n} {why}" for why, n in info["unusable_frames"].items())
    print(f"unusable      {info['n_frames_unusable']} frame(s) left out of training" + (f" ({reasons})" if reasons else ""))
    split = info.get("split")
    if split:
        per = split["observations_per_source"]
        how = (f"about every {split['seconds']:g} s" if split["mode"] == "fixed" else
               f"auto (clips over {split['auto_above_s']:g} s cut at pauses)" if split["mode"] == "auto" else "none")
        print(f"split         {how}: {sum(1 for n in per if n > 1)} of {len(per)} clip(s) split, "
              f"{sum(per)} observations")
    return 0


def _show(args: argparse.Namespace) -> int:
    from hierface.corpus.show import show_frame
    from hierface.corpus.store import Corpus
    from hierface.errors import CorpusError
    from hierface.io.files import check_output_file

    check_output_file(args.out)
    corpus = Corpus(args.corpus)
    if not 0 <= args.frame < corpus.n_frames:
        raise CorpusError(f"--frame {args.frame} is outside the corpus (0 .. {corpus.n_frames - 1})")
    show_frame(corpus, args.frame, args.out, scale=args.scale)
    print(f"wrote {args.out}")
    return 0


def _export(args: argparse.Namespace) -> int:
    from hierface.corpus.landmark_io import export_landmarks, parse_frame_ranges
    from hierface.corpus.store import Corpus
    from hierface.io.files import check_output_dir, check_output_file

    (check_output_dir if args.format == "pts" else check_output_file)(args.out)
    corpus = Corpus(args.corpus)
    n = export_landmarks(corpus, args.out, fmt=args.format, frames=parse_frame_ranges(args.frames, corpus.n_frames))
    print(f"wrote landmarks of {n} frame(s) to {args.out}")
    return 0


def _import(args: argparse.Namespace) -> int:
    from hierface.corpus.landmark_io import import_landmarks

    n = import_landmarks(args.corpus, args.source)
    print(f"replaced the landmarks of {n} frame(s) in {args.corpus}")
    return 0
