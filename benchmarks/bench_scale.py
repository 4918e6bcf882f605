"""Benchmark `hierface train` as a user runs it: wall time, CPU time, peak RSS, stage shares.

Every run is the command exactly as the README gives it (``hierface train CORPUS --hierarchy
model1 --out DIR``), under ``/usr/bin/time -v`` in a fresh output directory. Usage::

    python benchmarks/bench_scale.py threads CORPUS [--hierface EXE] [--repeats 1]
        # the README command with no environment variables against the same command with
        # OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1, alternating, in one run
    python benchmarks/bench_scale.py train CORPUS [--hierface EXE ...] [--label L ...] [--repeats 1]
        # one or more hierface executables (e.g. another checkout's .venv/bin/hierface as a baseline),
        # alternating, on the same corpus; ratios against the first
    python benchmarks/bench_scale.py length CORPUS_SHORT CORPUS_LONG [--label L ...] [--parallel]
        # the README command on corpora of different lengths, same executable: peak RSS (and where in the
        # run it was reached: RSS sampled against the progress the command reports), its ratio to the
        # first corpus's and its growth in bytes per frame, for the whole command and separately for the
        # hierarchy and for the speech stage after it
    python benchmarks/bench_scale.py length-rescore RESULTS.json [--note TEXT]
        # the summary of a `length` results file recomputed from its runs
    python benchmarks/bench_scale.py combine BASE.json NEW.json [--name train_model1] [--note TEXT]
        # several `train` results (e.g. two checkouts run side by side) in one results file, ratios
        # against the first
    python benchmarks/bench_scale.py compare MODEL_A MODEL_B [--name train_model1_equality]
        # how far model B (e.g. this checkout's) is from model A (a baseline's, same corpus): per node and
        # texture model the component counts, eigenvalues and principal angles, and the leading
        # per-frame parameters
    python benchmarks/bench_scale.py concat CORPUS1 CORPUS2 --out OUT
        # one corpus of several (landmarks, audio, observations concatenated; frames still decoded from
        # the source videos), for the 21-minute point (GRID s1 train + extra)
    python benchmarks/bench_scale.py subset CORPUS OUT --observations N
        # a corpus holding the first N observations of CORPUS (landmarks copied, frames still
        # decoded from the source videos), for the 3-minute point

Wall times on a shared host are noisy: compare ratios within one run, and the CPU times.
Results are printed and written as JSON to ``benchmarks/results/`` (``--json`` to choose).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
THREAD_VARS = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def timed(cmd: list[str], *, env: dict[str, str] | None = None, log: Path | None = None,
          sample_s: float = 2.0) -> dict:
    """Run ``cmd`` under ``/usr/bin/time -v``; wall, user+system CPU seconds and peak RSS (GiB).

    With ``log``, the command's output goes there and, every ``sample_s`` seconds, the resident memory of
    its largest process is sampled with the progress it has reported (the last tqdm bar's name and count,
    or the last line it printed): ``rss_timeline`` rows ``[seconds, MiB, stage, frames done]`` (also
    appended to ``LOG.rss.jsonl`` as they are taken, so a run that is stopped still has them) and
    ``peak_rss_by_stage_mib``.
    """
    full_env = {k: v for k, v in os.environ.items() if k not in THREAD_VARS}
    full_env.update(env or {})
    t0 = time.perf_counter()
    if log is None:
        proc = subprocess.run(["/usr/bin/time", "-v", *cmd], capture_output=True, text=True, env=full_env)
        wall, out, err, rc, timeline = time.perf_counter() - t0, proc.stdout, proc.stderr, proc.returncode, None
    else:
        samples = log.with_name(log.name + ".rss.jsonl")
        samples.unlink(missing_ok=True)
        timeline = []
        with open(log, "w") as fh:
            child = subprocess.Popen(["/usr/bin/time", "-v", *cmd], stdout=fh, stderr=subprocess.STDOUT, env=full_env)
            while child.poll() is None:
                rss = process_tree_rss_mib(child.pid)
                if rss:
                    row = [round(time.perf_counter() - t0, 1), round(rss, 1), *last_progress(log)]
                    timeline.append(row)
                    with open(samples, "a") as sf:
                        sf.write(json.dumps(row) + "\n")
                time.sleep(sample_s)
        wall, rc = time.perf_counter() - t0, child.returncode
        out, err = "", log.read_text(errors="replace")
    if log is not None and timeline is None:
        log.write_text(out + "\n" + err)
    if rc:
        sys.stderr.write(err[-4000:])
        raise SystemExit(f"command failed ({rc}): {' '.join(cmd)}")
    grab = lambda pat: float(re.search(pat, err).group(1))  # noqa: E731
    row = {"wall_s": round(wall, 1),
           "cpu_s": round(grab(r"User time \(seconds\): ([\d.]+)") + grab(r"System time \(seconds\): ([\d.]+)"), 1),
           "peak_rss_gib": round(grab(r"Maximum resident set size \(kbytes\): (\d+)") / 1024**2, 3)}
    if timeline:
        by_stage: dict[str, float] = {}
        for _t, rss, stage, _n in timeline:
            by_stage[stage] = max(by_stage.get(stage, 0.0), rss)
        row["peak_rss_by_stage_mib"] = by_stage
        row["rss_timeline"] = timeline
    return row


def process_tree_rss_mib(pid: int) -> float:
    """Resident memory (MiB) of the largest process in the tree under ``pid`` (what ``time -v`` reports as
    the maximum is that process's peak), 0 once it has gone."""
    best, stack = 0.0, [pid]
    while stack:
        p = stack.pop()
        try:
            status = Path(f"/proc/{p}/status").read_text()
            children = Path(f"/proc/{p}/task/{p}/children").read_text().split()
        except OSError:
            continue
        m = re.search(r"^VmRSS:\s+(\d+) kB", status, re.M)
        if m:
            best = max(best, int(m.group(1)) / 1024)
        stack += [int(c) for c in children]
    return best


_BAR = re.compile(r"([A-Za-z][\w ]*?):\s+\d+%\|.*?\|\s*(\d+)/(\d+)")


def last_progress(log: Path, *, tail: int = 4096) -> tuple[str, int | None]:
    """``(stage, frames done)`` from the end of a training log: the last tqdm bar, else the last line."""
    with open(log, "rb") as fh:
        fh.seek(max(0, fh.seek(0, os.SEEK_END) - tail))
        text = fh.read().decode(errors="replace")
    for part in reversed(re.split(r"[\r\n]", text)):
        part = part.strip()
        if not part:
            continue
        m = _BAR.search(part)
        if m:
            return m.group(1).strip(), int(m.group(2))
        return part[:60], None
    return "start", None


def stage_times(model_dir: Path) -> dict:
    """Hierarchy pass times and the speech stage's time from a trained model's manifest."""
    man = json.loads((model_dir / "manifest.json").read_text())
    out = {"hierarchy_s": man.get("timings", {}).get("total_s"),
           "hierarchy_passes_s": {k: v for k, v in man.get("timings", {}).items() if k != "total_s"},
           "n_used": man.get("n_used")}
    speech = man.get("stages", {}).get("speech", {})
    t = speech.get("timings") or speech.get("settings", {}).get("timings")
    if t is None:
        synth = model_dir / "speech" / "synth.json"
        if synth.exists():
            t = json.loads(synth.read_text()).get("settings", {}).get("timings")
    if t:
        out["speech_stage_s"] = round(sum(float(v) for v in t.values()), 1)
        out["speech_stage_timings_s"] = {k: float(v) for k, v in t.items()}  # speech model, SAM, HMCM, regressor
    return out


def train_once(exe: str, corpus: str, *, env: dict | None, work: Path, tag: str, extra: list[str] = ()) -> dict:
    out = work / tag
    shutil.rmtree(out, ignore_errors=True)
    work.mkdir(parents=True, exist_ok=True)
    row = timed([exe, "train", corpus, "--hierarchy", "model1", "--out", str(out), *extra], env=env,
                log=work / f"{tag}.log")
    row.update(stage_times(out))
    row["load_avg_at_end"] = [round(x, 2) for x in os.getloadavg()]  # 1, 5, 15 minutes: was the host quiet?
    return row


def _median(xs: list[float]) -> float:
    s = sorted(xs)
    return s[len(s) // 2] if len(s) % 2 else 0.5 * (s[len(s) // 2 - 1] + s[len(s) // 2])


def _summarise(runs: dict[str, list[dict]], base: str) -> dict:
    med = {k: {m: _median([r[m] for r in v]) for m in ("wall_s", "cpu_s", "peak_rss_gib")} for k, v in runs.items()}
    for k, v in med.items():
        v["wall_ratio_to_" + base] = round(v["wall_s"] / med[base]["wall_s"], 3)
        v["cpu_ratio_to_" + base] = round(v["cpu_s"] / med[base]["cpu_s"], 3)
    return med


def _write(name: str, result: dict, path: str | None) -> None:
    RESULTS.mkdir(exist_ok=True)
    dest = Path(path) if path else RESULTS / f"{name}.json"
    dest.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result["summary"], indent=1))
    print(f"wrote {dest}")


def _header(args: argparse.Namespace) -> dict:
    return {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "cpu": cpu_model(),
            "cores": os.cpu_count(), "host": platform.node(), "load_avg_at_start": os.getloadavg(),
            "commit": git_commit(), "corpus": args.corpus}


def figure(row: dict) -> str:
    """One line for a summary row: wall and CPU minutes, peak RSS."""
    return (f"{row['wall_s'] / 60:.1f} min wall, {row['cpu_s'] / 60:.1f} min CPU "
            f"({row['cpu_s'] / 2 / 60:.1f} min if both cores were free), {row['peak_rss_gib']:.2f} GiB peak")


def cmd_threads(args: argparse.Namespace) -> None:
    work = Path(args.work or tempfile.mkdtemp(prefix="bench_threads_"))
    runs: dict[str, list[dict]] = {"readme_command": [], "thread_env_vars": []}
    for i in range(args.repeats):
        for tag, env in (("readme_command", None), ("thread_env_vars", THREAD_VARS)):
            r = train_once(args.hierface, args.corpus, env=env, work=work, tag=f"{tag}{i}",
                           extra=(args.args or "").split())
            runs[tag].append(r)
            print(tag, r, flush=True)
    res = {**_header(args), "command": f"hierface train CORPUS --hierarchy model1 --out DIR {args.args or ''}",
           "runs": runs, "summary": _summarise(runs, "thread_env_vars")}
    _write(args.name or "threads_" + Path(args.corpus).name, res, args.json)


def cmd_train(args: argparse.Namespace) -> None:
    exes = args.hierface or [str(Path(sys.executable).with_name("hierface"))]
    labels = args.label or [f"exe{i}" for i in range(len(exes))]
    extras = [a.split() for a in (args.args or [""] * len(exes))]
    if not len(labels) == len(exes) == len(extras):
        raise SystemExit("give one --label (and one --args, if any) per --hierface")
    work = Path(args.work or tempfile.mkdtemp(prefix="bench_train_"))
    runs: dict[str, list[dict]] = {lab: [] for lab in labels}
    for i in range(args.repeats):
        for lab, exe, extra in zip(labels, exes, extras):
            r = train_once(exe, args.corpus, env=None, work=work, tag=f"{lab}{i}", extra=extra)
            runs[lab].append(r)
            print(lab, r, flush=True)
    res = {**_header(args), "command": "hierface train CORPUS --hierarchy model1 --out DIR [ARGS]",
           "executables": dict(zip(labels, exes)), "args": dict(zip(labels, args.args or [""] * len(exes))), "runs": runs, "summary": _summarise(runs, labels[0])}
    res["figure"] = {lab: figure(row) for lab, row in res["summary"].items()}
    _write(args.name or "train_" + Path(args.corpus).name, res, args.json)


#: the line ``hierface train`` prints when the hierarchy is saved; the speech stage follows it
_HIERARCHY_DONE = "trained model1 into"


def split_peaks(timeline: list) -> dict:
    """Peak sampled RSS (MiB) of the hierarchy (pass 1 to its save) and of what follows (speech stage,
    mode semantics), and the stage at which each was reached, from a :func:`timed` ``rss_timeline``."""
    out: dict = {}
    part = "hierarchy"
    for _t, rss, stage, n in timeline:
        if stage.startswith(_HIERARCHY_DONE):
            part = "speech_stage"
        if rss > out.get(f"peak_rss_{part}_mib", -1.0):
            out[f"peak_rss_{part}_mib"] = rss
            out[f"peak_{part}_at"] = [stage, n]
    return out


def length_summary(runs: dict[str, dict], labels: list[str]) -> dict:
    """Per run: times, peak RSS and its ratio to the first run's, the growth per frame, and the same for the
    hierarchy and speech-stage peaks of the sampled RSS."""
    base = runs[labels[0]]
    base_split = split_peaks(base.get("rss_timeline") or [])
    summary = {}
    for lab in labels:
        r = runs[lab]
        row = {k: r[k] for k in ("wall_s", "cpu_s", "peak_rss_gib", "n_frames", "n_used")}
        row["minutes"] = round(r["n_frames"] / 25 / 60, 1)
        row["peak_rss_ratio_to_" + labels[0]] = round(r["peak_rss_gib"] / base["peak_rss_gib"], 3)
        frames = r["n_frames"] - base["n_frames"]
        if frames:
            row["peak_growth_bytes_per_frame"] = round((r["peak_rss_gib"] - base["peak_rss_gib"]) * 2**30 / frames, 1)
        split = split_peaks(r.get("rss_timeline") or [])
        for part in ("hierarchy", "speech_stage"):
            key = f"peak_rss_{part}_mib"
            if key in split and key in base_split:
                row[key] = split[key]
                row[f"peak_{part}_at"] = split[f"peak_{part}_at"]
                row[f"{key[:-4]}_ratio_to_{labels[0]}"] = round(split[key] / base_split[key], 3)
                if frames:
                    row[f"{part}_growth_bytes_per_frame"] = round((split[key] - base_split[key]) * 2**20 / frames, 1)
        summary[lab] = row
    return summary


def cmd_length_rescore(args: argparse.Namespace) -> None:
    """Recompute a ``length`` results file's summary (e.g. after this script learnt new figures)."""
    res = json.loads(Path(args.results).read_text())
    labels = list(res["runs"])
    res["summary"] = length_summary(res["runs"], labels)
    res["figure"] = {lab: figure(res["runs"][lab]) for lab in labels}
    if args.note:
        res["note"] = args.note
    _write(Path(args.results).stem, res, args.results)


def cmd_length(args: argparse.Namespace) -> None:
    """The README command on corpora of different lengths (same executable): peak RSS against length."""
    import threading

    exe = args.hierface or str(Path(sys.executable).with_name("hierface"))
    work = Path(args.work or tempfile.mkdtemp(prefix="bench_length_"))
    labels = args.label or [Path(c).name for c in args.corpora]
    if len(labels) != len(args.corpora):
        raise SystemExit("give one --label per corpus")
    runs: dict[str, dict] = {}

    def one(lab: str, corpus: str) -> None:
        r = train_once(exe, corpus, env=None, work=work, tag=lab, extra=(args.args or "").split())
        r["n_frames"] = json.loads((Path(corpus) / "manifest.json").read_text())["n_frames"]
        if not args.keep:
            shutil.rmtree(work / lab, ignore_errors=True)
        runs[lab] = r
        print(lab, {k: v for k, v in r.items() if k != "rss_timeline"}, flush=True)

    if args.parallel:
        threads = [threading.Thread(target=one, args=(lab, c)) for lab, c in zip(labels, args.corpora)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if len(runs) != len(labels):
            raise SystemExit("a run failed (see its log in the work folder)")
    else:
        for lab, c in zip(labels, args.corpora):
            one(lab, c)
    summary = length_summary(runs, labels)
    res = {**_header(args), "corpus": dict(zip(labels, args.corpora)),
           "command": f"hierface train CORPUS --hierarchy model1 --out DIR {args.args or ''}".strip(),
           "parallel": bool(args.parallel), "runs": runs, "summary": summary}
    res["figure"] = {lab: figure(runs[lab]) for lab in labels}
    _write(args.name or "train_model1_length", res, args.json)


def cmd_subset(args: argparse.Namespace) -> None:
    """A corpus of the first N observations (one source per observation, as `corpus build` makes)."""
    from hierface.corpus.build import _write_audio
    from hierface.corpus.store import Corpus
    from hierface.io.files import read_npz, write_json, write_npz

    src, out, n = Corpus(args.corpus), Path(args.out), args.observations
    obs = src.observations[:n]
    stop, samples = obs[-1].frame_stop, obs[-1].sample_stop
    if [o.source for o in obs] != list(range(n)):
        raise SystemExit("subset expects one source per observation")
    out.mkdir(parents=True, exist_ok=True)
    write_npz(out / "landmarks.npz", {k: v[:stop] for k, v in read_npz(args.corpus + "/landmarks.npz").items()})
    write_json(out / "observations.json", {"observations": [o.to_dict() for o in obs]})
    _write_audio(out / "audio.flac", src.audio[:samples], src.audio_sample_rate)
    man = dict(src.manifest)
    man["identity"] = {**man["identity"], "sources": man["identity"]["sources"][:n], "subset_of": str(src.root)}
    man.update(sources=man["sources"][:n], n_frames=stop, n_audio_samples=samples, n_observations=n,
               n_frames_without_face=int(np.asarray(src.no_face[:stop]).sum()))
    write_json(out / "manifest.json", man)
    c = Corpus(out)
    print(f"wrote {out}: {c.n_frames} frames ({c.n_frames / c.fps / 60:.1f} min), {len(c.observations)} observations")


def cmd_concat(args: argparse.Namespace) -> None:
    """One corpus holding the frames, landmarks, audio and observations of several (same fps, frame size
    and audio rate), e.g. GRID s1's ``train`` and ``extra`` corpora for the 21-minute point."""
    from hierface.corpus.build import _write_audio
    from hierface.corpus.store import Corpus
    from hierface.io.files import read_npz, write_json, write_npz

    parts, out = [Corpus(c) for c in args.corpora], Path(args.out)
    first = parts[0]
    for c in parts[1:]:
        if (c.fps, c.frame_size, c.audio_sample_rate) != (first.fps, first.frame_size, first.audio_sample_rate):
            raise SystemExit(f"{c.root}: fps, frame size or audio rate differ from {first.root}")
    arrays, sources, observations, audio = {}, [], [], []
    frames = samples = 0
    for c in parts:
        lm = read_npz(c.root / "landmarks.npz")
        lm["unusable"] = np.asarray(c.unusable, dtype=np.int8)  # derived from no_face in older corpora
        for k, v in lm.items():
            arrays.setdefault(k, []).append(np.asarray(v))
        n_src = len(sources)
        sources += [{**src, "frame_offset": src["frame_offset"] + frames, "sample_offset": src["sample_offset"] + samples}
                    for src in c.manifest["sources"]]
        for o in c.observations:
            d = o.to_dict()
            d.update(source=d["source"] + n_src, frame_start=d["frame_start"] + frames,
                     frame_stop=d["frame_stop"] + frames, sample_start=d["sample_start"] + samples,
                     sample_stop=d["sample_stop"] + samples)
            observations.append(d)
        audio.append(c.audio)
        frames += c.n_frames
        samples += int(c.audio.size)
    missing = [k for k, v in arrays.items() if len(v) != len(parts)]
    if missing:
        raise SystemExit(f"the corpora do not all have the landmark arrays {missing}")
    out.mkdir(parents=True, exist_ok=True)
    write_npz(out / "landmarks.npz", {k: np.concatenate(v) for k, v in arrays.items()})
    write_json(out / "observations.json", {"observations": observations})
    _write_audio(out / "audio.flac", np.concatenate(audio), first.audio_sample_rate)
    man = dict(first.manifest)
    man["identity"] = {**man["identity"], "sources": [s["sha1"] for s in sources],
                       "concatenation_of": [str(c.root) for c in parts]}
    man.update(sources=sources, n_frames=frames, n_audio_samples=samples, n_observations=len(observations),
               n_frames_without_face=int(np.concatenate(arrays["no_face"]).sum()))
    man.pop("unusable_frames", None)
    write_json(out / "manifest.json", man)
    c = Corpus(out)
    print(f"wrote {out}: {c.n_frames} frames ({c.n_frames / c.fps / 60:.1f} min), {len(c.observations)} observations")


def cmd_combine(args: argparse.Namespace) -> None:
    """Several ``train`` results (e.g. a baseline and a change, run side by side) as one results file."""
    parts = [json.loads(Path(f).read_text()) for f in args.results]
    runs = {f"{lab}": r for p in parts for lab, r in p["runs"].items()}
    base = next(iter(parts[0]["runs"]))
    res = {**{k: parts[-1][k] for k in ("date", "cpu", "cores", "commit", "corpus") if k in parts[-1]},
           "host": platform.node(), "command": "hierface train CORPUS --hierarchy model1 --out DIR [ARGS]",
           "parts": [{k: p.get(k) for k in ("date", "commit", "corpus", "executables", "args", "load_avg_at_start")}
                     for p in parts],
           "runs": runs, "summary": _summarise(runs, base), "note": args.note or ""}
    res["figure"] = {lab: figure(row) for lab, row in res["summary"].items()}
    _write(args.name, res, args.json)


def _pca_diff(a, b) -> dict:
    """How far PCA model ``b`` is from ``a``: component counts, eigenvalues, and the largest principal angle
    (degrees) between their leading 10 and 50 components (orthonormal rows: the largest singular value of
    ``B - B A^T A`` is its sine)."""
    k = min(a.n_components, b.n_components)
    out = {"k": [int(a.n_components), int(b.n_components)]}
    if k:
        rel = np.abs(b.eigenvalues_[:k] - a.eigenvalues_[:k]) / a.eigenvalues_[:k]
        out["eig_rel_top10"] = float(rel[:10].max())
        out["eig_rel_all"] = float(rel.max())
        for top in (10, 50):
            t = min(top, k)
            A, B = a.components_[:t], b.components_[:t]
            sin = np.linalg.norm(B - (B @ A.T) @ A, ord=2)  # largest sine: accurate for tiny angles too
            out[f"angle_deg_top{top}"] = float(np.degrees(np.arcsin(min(sin, 1.0))))
    return out


def compare_models(dir_a: str, dir_b: str) -> dict:
    """Per node: the texture and appearance models' differences and the per-frame parameters' largest
    difference (relative to the parameter's largest magnitude) of model ``dir_b`` against ``dir_a``."""
    from hierface.hierarchy.model import HierarchicalModel

    ma, mb = HierarchicalModel.load(dir_a), HierarchicalModel.load(dir_b)
    out = {}
    for node in ma.spec.nodes:
        na, nb = ma.node_model(node.name), mb.node_model(node.name)
        row = {ch: _pca_diff(pa, pb) for ch, pa, pb in (("grey_level", na.glm.pca_, nb.glm.pca_),
                                                         ("luminance", na.luminance, nb.luminance),
                                                         ("hue", na.hue, nb.hue), ("saturation", na.saturation,
                                                                                   nb.saturation))}
        row["appearance_k"] = [int(na.appearance.eigenvalues_.size), int(nb.appearance.eigenvalues_.size)]
        pa, pb = ma.params(node.name), mb.params(node.name)
        used = np.all(np.isfinite(np.asarray(pa["pose"])), axis=1)
        for kind in ("c", "b_g", "b_l", "b_h", "b_s"):
            x, y = np.asarray(pa[kind])[used], np.asarray(pb[kind])[used]
            k = min(x.shape[1], y.shape[1], 10)  # the leading parameters (the rest are noise modes)
            scale = float(np.abs(x[:, :k]).max())
            row[f"{kind}_rel_top10"] = float(np.abs(x[:, :k] - y[:, :k]).max() / scale) if scale else 0.0
        out[node.name] = row
    return out


def cmd_compare(args: argparse.Namespace) -> None:
    res = {**_header(args), "model_a": args.model_a, "model_b": args.model_b,
           "nodes": compare_models(args.model_a, args.model_b)}
    worst = {key: max(float(v[ch][key]) for v in res["nodes"].values() for ch in ("grey_level", "luminance", "hue",
                                                                                  "saturation") if key in v[ch])
             for key in ("eig_rel_top10", "eig_rel_all", "angle_deg_top10", "angle_deg_top50")}
    worst.update({key: max(v[key] for v in res["nodes"].values())
                  for key in ("c_rel_top10", "b_g_rel_top10", "b_l_rel_top10", "b_h_rel_top10", "b_s_rel_top10")})
    res["summary"] = {"worst": worst, "component_counts_equal": all(
        v[ch]["k"][0] == v[ch]["k"][1] for v in res["nodes"].values() for ch in ("grey_level", "luminance", "hue",
                                                                                 "saturation"))
        and all(v["appearance_k"][0] == v["appearance_k"][1] for v in res["nodes"].values())}
    _write(args.name or "train_model1_equality", res, args.json)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    default_exe = str(Path(sys.executable).with_name("hierface"))
    t = sub.add_parser("threads")
    t.add_argument("corpus")
    t.add_argument("--hierface", default=default_exe)
    t.add_argument("--repeats", type=int, default=1)
    t.add_argument("--args", help="extra arguments of the train command (e.g. '--synth none --observations 5')")
    t.add_argument("--work", help="folder for the trained models and logs (default: a temporary folder)")
    t.add_argument("--json")
    t.add_argument("--name")
    t.set_defaults(func=cmd_threads)
    r = sub.add_parser("train")
    r.add_argument("corpus")
    r.add_argument("--hierface", action="append")
    r.add_argument("--label", action="append")
    r.add_argument("--args", action="append", help="extra arguments of the train command, one string per --hierface "
                   "(e.g. '--workers 2')")
    r.add_argument("--repeats", type=int, default=1)
    r.add_argument("--work")
    r.add_argument("--name")
    r.add_argument("--json")
    r.set_defaults(func=cmd_train)
    g = sub.add_parser("length", help="peak RSS against corpus length: the README command on each corpus")
    g.add_argument("corpora", nargs="+")
    g.add_argument("--label", action="append")
    g.add_argument("--hierface")
    g.add_argument("--args", help="extra arguments of the train command")
    g.add_argument("--parallel", action="store_true", help="run the corpora at the same time (peaks unaffected, "
                   "times longer)")
    g.add_argument("--keep", action="store_true", help="keep the trained models (default: deleted, logs kept)")
    g.add_argument("--work")
    g.add_argument("--name")
    g.add_argument("--json")
    g.set_defaults(func=cmd_length, corpus=None)
    g2 = sub.add_parser("length-rescore", help="recompute the summary of a `length` results file")
    g2.add_argument("results")
    g2.add_argument("--note")
    g2.set_defaults(func=cmd_length_rescore, corpus=None)
    s = sub.add_parser("subset")
    s.add_argument("corpus")
    s.add_argument("out")
    s.add_argument("--observations", type=int, required=True)
    s.set_defaults(func=cmd_subset)
    j = sub.add_parser("concat", help="one corpus of several (e.g. GRID s1 train + extra, 21 minutes)")
    j.add_argument("corpora", nargs="+")
    j.add_argument("--out", required=True)
    j.set_defaults(func=cmd_concat)
    q = sub.add_parser("compare", help="how far model B is from model A (the same corpus, two checkouts)")
    q.add_argument("model_a")
    q.add_argument("model_b")
    q.add_argument("--name")
    q.add_argument("--json")
    q.set_defaults(func=cmd_compare, corpus=None)
    c = sub.add_parser("combine")
    c.add_argument("results", nargs="+", help="results files of `train` runs; ratios against the first one's run")
    c.add_argument("--name", default="train_model1")
    c.add_argument("--note")
    c.add_argument("--json")
    c.set_defaults(func=cmd_combine)
    args = ap.parse_args()
    args.func(args)


if __name__ == "__main__":
    main()
