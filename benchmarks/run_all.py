"""Re-measure the headline figures and rewrite BENCHMARKS.md's headline table.

Usage (from the repository root, after ``make install``; GRID s1 and the LibriVox sentences in
``../shared/data`` as for the tests)::

    .venv/bin/python benchmarks/run_all.py                    # everything (hours on 2 cores)
    .venv/bin/python benchmarks/run_all.py --only animate,model_load
    .venv/bin/python benchmarks/run_all.py --dry-run          # print the commands only
    .venv/bin/python benchmarks/run_all.py --from-results     # no measuring: rebuild the table from JSON

Each benchmark is one of the scripts in ``benchmarks/``, run as a child process with the command
printed in the table. They write their JSON to ``benchmarks/results/``; after each successful run
this script records the date, the commit (``git rev-parse --short HEAD``), the host (``lscpu``'s
model name and CPU count) and the load average in ``benchmarks/results/run_all.json``. The table
between ``<!-- headline:start -->`` and ``<!-- headline:end -->`` in BENCHMARKS.md is then
rewritten from those files. A capability whose JSON is missing keeps the row written in ``KEPT``
below (its original date and host, marked "kept").

Models and corpora: ``visual_speech`` builds the GRID s1 corpora and a model2 under ``--work``
(default ``bench_work/``); the other benchmarks that need a corpus or a model use those, so run
``visual_speech`` first on a fresh clone (the default order does).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
DOC = ROOT / "BENCHMARKS.md"
SIDECAR = RESULTS / "run_all.json"
START, END = "<!-- headline:start -->", "<!-- headline:end -->"
PY = ".venv/bin/python"
LIBRIVOX = "../shared/data/speech/librivox"
SENTENCE = f"{LIBRIVOX}/sense_and_sensibility_01_austen_64kb-0870.wav"


def bench(work: str) -> list[dict]:
    """The headline benchmarks, in the order they run. ``cmd`` is a shell line run from the root."""
    m2 = f"{work}/m2"
    return [
        dict(name="visual_speech", capability="Synthesise: visual speech (held-out GRID s1 dev)",
             json="visual_speech.json", row=row_visual_speech,
             cmd=f"{PY} benchmarks/bench_visual_speech.py --work {work}"),
        dict(name="corpus_build", capability="Acquire: corpus build (GRID s1, 180 clips)",
             json="corpus_build.json", row=row_corpus_build,
             cmd=f"{PY} benchmarks/bench_corpus_build.py --jobs 2 --json benchmarks/results/corpus_build.json"),
        dict(name="train", capability="Learn: `hierface train` model1 + SAM + HMCM as the README runs it (9 min of GRID s1)",
             json="train_model1.json", row=row_train,
             cmd=f"{PY} benchmarks/bench_scale.py train {work}/s1_train --label readme --args '--synth sam,hmcm'"
                 " --json benchmarks/results/train_model1.json"),
        dict(name="train_length", capability="Learn: memory in corpus length, the README command (model1 and its default"
                                              " speech stage) on 63 against 9 minutes of GRID s1",
             json="train_model1_length_63min.json", row=row_train_length,
             cmd=f"{PY} benchmarks/bench_scale.py concat {work}/s1_train {work}/s1_extra {work}/s1_train {work}/s1_extra"
                 f" {work}/s1_train {work}/s1_extra --out {work}/s1_63min && {PY} benchmarks/bench_scale.py length"
                 f" {work}/s1_train {work}/s1_63min --label s1_9min --label s60_63min --parallel --work {work}/length"
                 " --json benchmarks/results/train_model1_length_63min.json"),
        dict(name="footage", capability="Acquire + learn: your own footage, 1 minute (build + train model1)",
             json="footage.json", row=row_footage,
             cmd=f"{PY} benchmarks/bench_footage.py --sizes 360,720,1080 --json benchmarks/results/footage.json"),
        dict(name="pca_merge", capability="Learn: PCA by chunks (eigenspace merge)",
             json="pca_merge.json", row=row_pca_merge,
             cmd=f"{PY} benchmarks/bench_pca_merge.py --n 2000 --d 4000 --chunk 500"
                 " --out benchmarks/results/pca_merge.json"),
        dict(name="mfcc", capability="Acquire: speech features (MFCC, 9 min of audio)",
             json="mfcc.json", row=row_mfcc,
             cmd=f"{PY} benchmarks/bench_mfcc.py --json benchmarks/results/mfcc.json"),
        dict(name="animate", capability="Reconstruct/animate: render speed, `hierface animate` (model2, 7.1 s sentence)",
             json="animate_model2_librivox.json", row=row_animate,
             cmd=f"{PY} benchmarks/bench_animate.py --model {m2} --speech {SENTENCE}"
                 " --keyframes none --repeats 3 --json benchmarks/results/animate_model2_librivox.json"),
        dict(name="animate_long", capability="Reconstruct/animate: render speed (model2, 49.5 s of speech)",
             json="animate_model2_librivox_long.json", row=row_animate,
             cmd=f"{PY} benchmarks/bench_animate.py --model {m2} --speech"
                 f" {LIBRIVOX}/*.wav {LIBRIVOX}/*.wav --keyframes none --repeats 3"
                 " --json benchmarks/results/animate_model2_librivox_long.json"),
        dict(name="model_load", capability="Model loading: `animate` start-up to first frame (model2)",
             json="model_load_m2.json", row=row_model_load,
             cmd=f"{PY} benchmarks/bench_model_load.py --model {m2} --repeats 9"
                 " --json benchmarks/results/model_load_m2.json"),
        dict(name="live", capability="Live serving: `hierface serve`, 1 stream of 10 minutes (model2)",
             json="live_model2_600s.json", row=row_live,
             cmd=f"{PY} benchmarks/bench_live.py --model {m2} --seconds 600 --max-lag 600 --animate-repeats 5"
                 " --batches 1,4 --json benchmarks/results/live_model2_600s.json"),
    ]


# Rows for capabilities no script re-measures here (or whose JSON is not in benchmarks/results/):
# the newest figure in BENCHMARKS.md, with its original date, host and commit.
KEPT = {
    "visual_speech": ("regress: shape RMS **0.819x**, luminance **0.843x**, opening r **0.845**; select (default) "
                      "0.903x / 0.992x / 0.825", "mean mouth 1.40 px / 4.99; other clip's audio r 0.496",
                      "AMD EPYC, 2 CPUs, load 6-17", "2026-12-17", "e00ccc8"),
    "corpus_build": ("**242 frames/s**, 55.7 s, 364 MB peak (`--jobs 2`)", "dlib detect-every-frame ~100 frames/s "
                     "per core", "2-core x86_64 VM (CPU model not recorded), load ~2.8", "2026-12-12 (kept)", "-"),
}

# Rows that no script in this file re-measures at all (kept verbatim, after the measured ones).
STATIC = [
    ("Learn: speech stage of model2 (9 min)", "SAM **6.8 s**, HMCM **9.3 s** of CPU (one BLAS thread, the budget `hierface train` itself sets with its default `--jobs 2`); trajectory "
     "regressor 386 s wall (load ~15, commit e00ccc8)", "the fits before, same data: SAM 23.3 s, HMCM 96.9 s of CPU "
     "(3.4x, 10.4x)", "AMD EPYC, 2 CPUs", "2026-12-17", "fc77f8b",
     "`.venv/bin/python benchmarks/bench_speech_fit.py fit bench_work/m2 --out new.npz` (`benchmarks/results/speech_fit_m2r.json`)"),
    ("Evaluate: McGurk experiment (simulated 20 participants)", "planted effect recovered: type F(1, 19) = 68.9, "
     "size F(2, 38) = 12.1 (responses **simulated**, not human)", "planted P(McGurk) real 0.45-0.75, synthetic "
     "0.35-0.42", "AMD EPYC, 2 CPUs, Chromium 156, load 12-15", "2026-12-17 22:11", "dd4b72a",
     "see [McGurk](#evaluate-mcgurk-experiment) (`benchmarks/results/mcgurk.md`)"),
    ("Evaluate: synthetic speaker vs known truth", "HMCM + deltas: opening r mean **0.801**, median 0.834 (thesis "
     "HMCM 0.761 / 0.795)", "other clip's speech r 0.263", "AMD EPYC, 2 CPUs, load 8-11", "2026-12-18 03:20",
     "1652d17",
     "`.venv/bin/python -m pytest -s tests/synthesis/test_truth_opening.py`"),
    ("Test suite, fresh clone (CI=true)", "**1084 passed**, 1 skipped in **953 s** of pytest (17.3 min with the "
     "install)", "b9cfa20, same host, same day: 1080 passed in 766 s; 9690835, 2026-12-24 02:25: 1062 passed in "
     "655 s; 2-core VM, 2026-12-12: 565 passed in 400 s", "AMD EPYC, 2 CPUs, load ~1.3", "2026-12-24 05:26",
     "c00aba8", "`CI=true bash .ci/run`"),
    ("Demo (`make demo`, fresh clone)", "**2 min 52 s** after `make test`'s install, exit 0, 1.77 GiB peak; default "
     "`select` mouth vs the generator's true opening r = 0.784 (its 3 held-out sentences; `vtln` front end, the "
     "default since 6830036; 0.783 with `cmn` at 9690835; six 3-sentence splits of the same speaker average 0.808)",
     "b9cfa20, same host, same day: 2 min 33 s and 2 min 16 s, r 0.784; 9690835: 1 min 54 s; 2-core VM, "
     "2026-12-12: 2 min 56 s (HMCM r 0.765)", "AMD EPYC, 2 CPUs, load ~1.3", "2026-12-24 05:29", "c00aba8",
     "`make demo`"),
]


# What the sidecar would say for results files written before this script existed (their JSON names
# no commit or CPU model); taken from the reports of the runs that wrote them.
# Applied only while the JSON still carries the date in "match" (a rerun outside this script replaces it).
PRIOR = {
    "animate": {"match": "2026-12-12 22:59", "host": "2-core x86_64 VM (CPU model not recorded), load 1.0-1.6"},
    "animate_long": {"match": "2026-12-12 23:00", "host": "2-core x86_64 VM (CPU model not recorded), load 1.0-1.6"},
    "model_load": {"match": "2026-12-17 12:19", "host": "AMD EPYC, 2 CPUs, load ~15",
                   "commit": "dc18e09 (baseline b1180bf)"},
    "visual_speech": {"match": "2026-12-17", "host": "AMD EPYC, 2 CPUs, load 6-17"},
    "footage": {"match": "2026-12-17", "host": "AMD EPYC, 2 CPUs, heavily shared"},
}


def _load(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _git_commit_of(path: Path) -> str:
    """The commit that last changed a results file (when the JSON and the sidecar name none)."""
    proc = subprocess.run(["git", "-C", str(ROOT), "log", "-1", "--format=%h", "--", str(path)],
                          capture_output=True, text=True)
    return (proc.stdout.strip() + " (file)") if proc.stdout.strip() else "-"


def _host() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        fields = dict(line.split(":", 1) for line in out.splitlines() if ":" in line)
        return f"{fields['Model name'].strip()}, {fields['CPU(s)'].strip()} CPUs"
    except (OSError, KeyError):
        return f"{platform.machine()}, {os.cpu_count()} CPUs"


def _f(x, fmt=".0f"):
    return format(x, fmt)


# --- one function per results file: (figure, floor) -------------------------------------------------

def row_visual_speech(d):
    rows = d["protocols"]["dev"]["methods"]
    best = d["protocols"]["dev"]["checks"]["best_method"]
    b, mean, mis = rows[best], rows["mean_mouth"], rows.get("mismatched_audio", {})
    fig = (f"{best}: shape RMS **{b['shape_ratio']:.3f}x**, luminance **{b['luminance_ratio']:.3f}x**, "
           f"opening r **{b['mouth_open_corr']:.3f}**")
    if "select" in rows and best != "select":
        s = rows["select"]
        fig += f"; select (default) {s['shape_ratio']:.3f}x / {s['luminance_ratio']:.3f}x / {s['mouth_open_corr']:.3f}"
    floor = f"mean mouth {mean['rms_shape_px']:.2f} px / {mean['rms_luminance']:.2f}"
    if mis:
        floor += f"; other clip's audio r {mis['mouth_open_corr']:.3f}"
    base = d.get("baseline")
    if base:
        floor += (f"; {base['label']}: {base['shape_ratio']:.3f}x / {base['luminance_ratio']:.3f}x / "
                  f"{base['mouth_open_corr']:.3f}")
    return fig, floor


def row_corpus_build(d):
    fig = (f"**{d['build_fps']:.0f} frames/s**, {d['build_seconds']:.1f} s for {d['build_frames']} frames "
           f"(`--jobs {d['build_jobs']}`)")
    floor = (f"dlib detect-every-frame {d['dlib_detect_every_frame_fps_median']:.0f} frames/s on one core "
             f"({d['build_fps_over_detect_baseline']:.1f}x)")
    return fig, floor


def row_train(d):
    """The newest run of the results file; with several (``bench_scale.py combine``), the first is the baseline."""
    labels = list(d["summary"])
    runs = list(d["summary"].values())
    s = runs[-1]
    figure = (f"**{s['wall_s'] / 60:.1f} min** wall, {s['cpu_s'] / 60:.1f} min CPU, "
              f"**{s['peak_rss_gib']:.2f} GiB** peak")
    floor = "9 min of footage"
    if len(runs) > 1:
        b = runs[0]
        floor += (f"; the code before ({labels[0]}): {b['wall_s'] / 60:.1f} min wall, {b['cpu_s'] / 60:.1f} min CPU, "
                  f"{b['peak_rss_gib']:.2f} GiB (wall {b['wall_s'] / s['wall_s']:.2f}x, CPU {b['cpu_s'] / s['cpu_s']:.2f}x)")
    return figure, floor


def row_footage(d):
    r = d["rows"]
    parts = [f"{k}p: {v['total_s'] / 60:.1f} min, {v['peak_rss_mib'] / 1024:.2f} GiB" if k != "360" else
             f"360x288: **{v['total_s'] / 60:.1f} min**, {v['peak_rss_mib'] / 1024:.2f} GiB" for k, v in r.items()]
    secs = next(iter(r.values()))["n_frames"] / next(iter(r.values()))["fps"]
    floor = f"{secs:.0f} s of footage"
    if "ratio_1080_vs_720" in d:
        floor += f"; 1080p / 720p {d['ratio_1080_vs_720']:.2f}x"
    return "; ".join(parts), floor


def row_pca_merge(d):
    c, b = d["chunked"], d["batch"]
    return (f"chunked **{c['seconds']:.1f} s**, {c['peak_bytes'] / 2**20:.0f} MB",
            f"batch PCA {b['seconds']:.1f} s, {b['peak_bytes'] / 2**20:.0f} MB (same run)")


def row_mfcc(d):
    r = next(r for r in d["results"] if "default" in r["task"] or r["task"].startswith("hierface mfcc"))
    return (f"{d['audio']['seconds']:.0f} s of audio in **{r['seconds']:.2f} s**",
            f"real time: **{r['x_real_time']:,.0f}x**")


def row_animate(d):
    m = d["median"]
    fig = (f"render_video / encode alone **{m['ratio']:.2f}x**; render {m['render_fps']:.0f} frames/s "
           f"({d['n_frames']} frames at {d['fps']} fps)")
    floor = f"encode alone {m['encode_fps']:.0f} frames/s"
    if "x_real_time" in m:
        fig += f"; `animate` {m['animate_s']:.2f} s"
        floor += f"; real time: `animate` **{m['x_real_time']:.2f}x**"
    return fig, floor


def row_model_load(d):
    med = d["medians"]
    fig = f"first frame **{med['checked']['first_frame_s']:.2f} s** (checksums verified)"
    if "baseline" in med:
        floor = (f"before checksums {med['baseline']['first_frame_s']:.2f} s "
                 f"(**{d['checked_over_baseline']:.2f}x**)")
    else:
        floor = f"same model without checksums {med['unchecked']['first_frame_s']:.2f} s"
    return fig, floor


def row_train_length(d):
    short, long_ = (d["summary"][k] for k in ("s1_9min", "s60_63min"))
    hier, speech = long_["peak_rss_hierarchy_mib"], long_["peak_rss_speech_stage_mib"]
    hier_ratio = long_["peak_rss_hierarchy_ratio_to_s1_9min"]
    detail = (f"the peak in the hierarchy, {hier:.0f} MiB ({hier_ratio:.2f}x its 9-minute one); the speech stage "
              f"{speech:.0f} MiB" if hier >= speech else
              f"the peak in the speech stage, {speech:.0f} MiB; the hierarchy {hier:.0f} MiB ({hier_ratio:.2f}x)")
    fig = (f"63 min: **{long_['peak_rss_gib']:.2f} GiB** peak, **{long_['peak_rss_ratio_to_s1_9min']:.2f}x** the 9-minute "
           f"{short['peak_rss_gib']:.2f} GiB ({detail}); {long_['wall_s'] / 60:.0f} min wall, "
           f"{long_['cpu_s'] / 60:.0f} min CPU")
    floor = (f"9 min, same run: {short['wall_s'] / 60:.0f} min wall, {short['cpu_s'] / 60:.1f} min CPU; "
             f"{long_['minutes'] / short['minutes']:.1f}x the frames")
    return fig, floor


def row_live(d):
    s = d["per_session"][0]
    lat = s["latency_ms"]
    fig = (f"latency median **{lat['median']:.0f} ms**, p95 {lat['p95']:.0f} ms (lookahead {s['lookahead_ms']:.0f} ms "
           f"excluded); {s['fps']:.1f} fps (lowest 10 s: {s['fps_min_10s']:.1f}), {s['dropped']} dropped, drift "
           f"{s['drift_ms']:.0f} ms over {d['seconds'] / 60:.0f} min; server CPU {d['server_cpu']['ms_per_frame']:.1f} "
           f"ms/frame")
    rss = d.get("rss_mb")
    if rss:
        fig += f"; RSS +{rss['growth_after_10s']:.0f} MB after the first 10 s (+{rss['growth']:.0f} MB with the session's set-up)"
    floor = f"real time: {s['fps_out']} fps = {1000 / s['fps_out']:.0f} ms/frame"
    one = next((r for r in d.get("batch_runs", []) if r.get("batch") == 1), None)
    if one is not None and d.get("batch") not in (None, 1):
        hold = f" --batch-hold-ms {d['batch_hold_ms']}" if d.get("batch_hold_ms") not in (None, "0", 0) else ""
        fig = f"`--batch {d['batch']}{hold}`: " + fig
        p1 = one["per_session"][0]
        floor = (f"`--batch 1`, same run: {one['server_cpu_ms_per_frame']:.1f} ms/frame, latency median "
                 f"{p1['latency_ms']['median']:.0f} ms, p95 {p1['latency_ms']['p95']:.0f} ms, {p1['dropped']} dropped; " + floor)
    if d.get("animate"):
        a = d["animate"]
        floor += f"; POST /animate of {a['audio_s']:.0f} s **{a['x_real_time']:.2f}x** real time"
        if "median_server_cpu_s" in a:
            floor += f" ({a['median_server_cpu_s']:.2f} s of server CPU)"
    return fig, floor


# --- the table ---------------------------------------------------------------------------------------

def build_rows(benches: list[dict]) -> list[tuple]:
    side = _load(SIDECAR) or {}
    rows = []
    for b in benches:
        path = RESULTS / b["json"]
        d = _load(path)
        cmd = f"`{b['cmd']}`"
        got = None
        if d is not None:
            try:
                got = b["row"](d)
            except (KeyError, TypeError, StopIteration, IndexError, ValueError, ZeroDivisionError) as exc:
                print(f"{b['name']}: {path.name} not understood ({exc!r}); keeping the old row", file=sys.stderr)
        if got is None:
            if b["name"] in KEPT:
                fig, floor, host, date, commit = KEPT[b["name"]]
                rows.append((b["capability"], fig, floor, host, date, commit, cmd))
            continue
        meta = side.get(b["name"])
        if not meta:
            prior = PRIOR.get(b["name"], {})
            meta = prior if str(d.get("date", "")).startswith(prior.get("match", "\0")) else {}
        host = meta.get("host") or d.get("cpu") or d.get("machine") or (d.get("host") or {}).get("cpu") or "-"
        if isinstance(host, dict):
            host = host.get("processor") or host.get("platform") or "-"
        if "load" in meta:
            host += f", load {meta['load']}"
        elif not meta.get("host") and (d.get("load_average") or d.get("load_avg")):
            la = d.get("load_average") or d.get("load_avg")
            if isinstance(la, list):
                host += f", load {max(float(x) for x in la):.1f}"
        date = str(meta.get("date") or d.get("date") or "-")[:16]
        commit = meta.get("commit") or d.get("commit") or _git_commit_of(path)
        rows.append((b["capability"], *got, host, date, commit, cmd))
    rows += STATIC
    order = ["Acquire", "Learn", "Synthesise", "Reconstruct", "Live", "Model", "Evaluate", "Test", "Demo"]
    return sorted(rows, key=lambda r: next((i for i, k in enumerate(order) if r[0].startswith(k)), len(order)))


def render_table(rows: list[tuple]) -> str:
    head = ("| capability | current figure | floor / baseline (same run) | host | date | commit | command |\n"
            "|---|---|---|---|---|---|---|\n")
    body = "\n".join("| " + " | ".join(str(c).replace("|", "\\|") if i != 6 else str(c)
                                       for i, c in enumerate(r)) + " |" for r in rows)
    note = ("\n\n*Rewritten by `benchmarks/run_all.py` from `benchmarks/results/*.json`; rows marked \"kept\" were "
            "not re-measured (their figure, date and host are the original ones). \"(file)\" after a commit: the "
            "commit that recorded the results file, the JSON names none.*")
    return head + body + note


def rewrite_doc(table: str) -> None:
    text = DOC.read_text(encoding="utf-8")
    if START not in text or END not in text:
        raise SystemExit(f"{DOC.name} has no {START} ... {END} markers")
    pre, rest = text.split(START, 1)
    _, post = rest.split(END, 1)
    DOC.write_text(pre + START + "\n" + table + "\n" + END + post, encoding="utf-8")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", help="comma-separated names (default: all): "
                    + ",".join(b["name"] for b in bench("bench_work")))
    ap.add_argument("--work", default="bench_work", help="where corpora and models are built (relative to the root)")
    ap.add_argument("--dry-run", action="store_true", help="print the commands, run nothing, write nothing")
    ap.add_argument("--from-results", action="store_true", help="measure nothing: rewrite the table from the JSON")
    args = ap.parse_args(argv)
    benches = bench(args.work)
    names = [b["name"] for b in benches]
    chosen = names if not args.only else [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = sorted(set(chosen) - set(names))
    if unknown:
        raise SystemExit(f"unknown benchmark(s): {', '.join(unknown)} (known: {', '.join(names)})")

    if args.dry_run:
        for b in benches:
            if b["name"] in chosen:
                print(f"# {b['name']}: {b['capability']}\n{b['cmd']}")
        print(f"# then: rewrite the headline table of {DOC.name} from {RESULTS.relative_to(ROOT)}/")
        return 0

    failed = []
    if not args.from_results:
        side = _load(SIDECAR) or {}
        for b in benches:
            if b["name"] not in chosen:
                continue
            print(f"\n### {b['name']}\n$ {b['cmd']}", flush=True)
            load = os.getloadavg()[0]
            proc = subprocess.run(b["cmd"], shell=True, cwd=ROOT)
            if proc.returncode:
                print(f"{b['name']} failed (exit {proc.returncode}); its row keeps the previous figure",
                      file=sys.stderr)
                failed.append(b["name"])
                continue
            commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                                    capture_output=True, text=True).stdout.strip()
            side[b["name"]] = {"date": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                               "commit": commit or "-", "host": _host(),
                               "load": f"{load:.1f}-{os.getloadavg()[0]:.1f}"}
            SIDECAR.write_text(json.dumps(side, indent=2) + "\n", encoding="utf-8")

    rewrite_doc(render_table(build_rows(benches)))
    print(f"rewrote the headline table in {DOC.name}")
    if failed:
        print("failed: " + ", ".join(failed), file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
