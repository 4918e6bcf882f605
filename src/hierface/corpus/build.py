"""Building a corpus directory from video clips (the *Acquire* stage).

The build is resumable and idempotent:

1. Inputs are checked first (:mod:`hierface.corpus.precheck`: every video opens,
   has sound, a usable frame rate and a face of a usable size; frame rates and
   sizes agree; every ``.align`` file parses and fits its clip), so bad input
   fails in seconds, before any long work starts and before anything is written.
2. Landmarking runs in *units* (a clip, or a segment of at most
   ``unit_frames`` frames of a long video), in parallel over ``jobs``
   processes. Each finished unit is saved at once under ``OUT/work/``; an
   interrupted build started again skips finished units.
3. When every unit is done, the observations are made (long clips cut at
   pauses, :mod:`hierface.corpus.split`), frames the face model cannot learn
   from are flagged (:mod:`hierface.corpus.quality`), the arrays, observations
   and audio are written and ``manifest.json`` last: its presence means the
   corpus is complete. It records every input (path, size, SHA-1) and option; a
   re-run with the same inputs does no work at all, and one with a corrected
   alignment, another ``split`` or a replaced video redoes only what changed.

An output folder that holds a *different* corpus (other sources or settings)
is refused rather than overwritten.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import logging
import multiprocessing as mp
import os
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from hierface import __version__
from hierface.corpus.alignment import AlignedWord, check_fits, parse_align, transcript
from hierface.corpus.precheck import FACE_FRAMES, ClipCheck, check_inputs
from hierface.corpus.quality import REASONS, count_reasons, frame_quality
from hierface.corpus.split import Segment, SplitOptions, parse_split, plan_split, words_in
from hierface.corpus.store import FORMAT_NAME, FORMAT_VERSION, Corpus, Observation, Source
from hierface.errors import CorpusError, MediaError
from hierface.io import media
from hierface.io.files import read_json, read_npz, sha1_of_file, write_json, write_npz

log = logging.getLogger(__name__)

LANDMARKERS = ("dlib", "dsm")


@dataclass(frozen=True)
class BuildSettings:
    """What determines a corpus's content (changing any of it makes a different corpus)."""

    landmarker: str = "dlib"
    redetect_every: int = 25
    upsample: int = 0
    seed_landmarks_sha1: str | None = None

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class _Unit:
    source_index: int
    path: str
    start: int
    stop: int | None  # None: to the end of the video
    out_file: str


@dataclass
class BuildReport:
    corpus: Corpus
    did_work: bool
    seconds: float
    frames_landmarked: int

    @property
    def frames_per_second(self) -> float:
        return self.frames_landmarked / self.seconds if self.seconds > 0 else float("nan")


# -- worker side -------------------------------------------------------------------
_WORKER_LANDMARKER = None
_WORKER_SETTINGS: tuple[int, int] | None = None


def _init_worker(redetect_every: int, upsample: int, blas_threads: int = 1) -> None:
    """Initialiser of a worker process."""
    from threadpoolctl import threadpool_limits

    # the main process decides when to stop: Ctrl-C (sent to the whole process group) must not raise here
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threadpool_limits(limits=blas_threads)  # for the life of the worker process
    _make_landmarker(redetect_every, upsample)


def _make_landmarker(redetect_every: int, upsample: int) -> None:
    global _WORKER_LANDMARKER, _WORKER_SETTINGS
    from hierface.landmarks.dlib68 import DlibLandmarker

    _WORKER_LANDMARKER = DlibLandmarker(redetect_every=redetect_every, upsample=upsample)
    _WORKER_SETTINGS = (redetect_every, upsample)


def _landmark_unit(unit: _Unit) -> tuple[str, int]:
    """Landmark one unit with the worker's landmarker and save its arrays."""
    lm = _WORKER_LANDMARKER
    lm.reset()
    rows = []
    for frame in media.iter_frames(unit.path, start=unit.start, stop=unit.stop):
        rows.append(lm(frame))
    n = len(rows)
    if n == 0:
        raise MediaError(f"{unit.path}: no frames decoded from frame {unit.start}")
    write_npz(
        unit.out_file,
        {
            "landmarks": np.stack([r.points for r in rows]).astype(np.float32),
            "confidence": np.array([r.confidence for r in rows], np.float32),
            "no_face": np.array([not r.has_face for r in rows], bool),
            "n_faces": np.array([r.n_faces for r in rows], np.int16),
            "detected": np.array([r.detected for r in rows], bool),
            "box": np.stack([r.box for r in rows]).astype(np.float32),
            "start": np.array(unit.start),
        },
        compress=False,
    )
    return unit.out_file, n


# -- main side ---------------------------------------------------------------------
def _progress(total: int, desc: str, enabled: bool):
    from hierface.progress import progress_bar

    return progress_bar(total=total, desc=desc, unit="frame", enabled=enabled)


def _read_alignments(videos: Sequence[Path], infos: Sequence[ClipCheck], align_dir: Path | None):
    alignments: list[list[AlignedWord] | None] = []
    missing = []
    for path, info in zip(videos, infos):
        if align_dir is None:
            alignments.append(None)
            continue
        align_path = align_dir / f"{path.stem}.align"
        if not align_path.exists():
            missing.append(path.stem)
            alignments.append(None)
            continue
        words = parse_align(align_path)
        if info.duration_s is not None:
            check_fits(words, duration_s=info.duration_s, path=align_path)
        alignments.append(words)
    if missing:
        log.warning("%d clip(s) have no .align file in %s (e.g. %s); their observations have no transcript",
                    len(missing), align_dir, ", ".join(missing[:3]))
    return alignments


def _plan_units(videos: Sequence[Path], sha1s: Sequence[str], infos, work: Path, unit_frames: int) -> list[_Unit]:
    units = []
    for k, (path, sha1, info) in enumerate(zip(videos, sha1s, infos)):
        est = int(round((info.duration_s or 0) * float(info.fps)))
        if est <= unit_frames * 1.5:
            bounds = [(0, None)]
        else:
            starts = list(range(0, est, unit_frames))
            bounds = [(s, s + unit_frames) for s in starts[:-1]] + [(starts[-1], None)]
        for start, stop in bounds:
            units.append(_Unit(k, str(path), start, stop, str(work / f"lm_{sha1[:16]}_{start:07d}.npz")))
    return units


def build_corpus(
    videos: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    *,
    align_dir: str | os.PathLike | None = None,
    landmarker: str = "dlib",
    jobs: int = 1,
    seed_landmarks: str | os.PathLike | None = None,
    store_frames: bool = False,
    redetect_every: int = 25,
    upsample: int = 0,
    unit_frames: int = 1500,
    progress: bool = True,
    dsm_options: dict | None = None,
    client=None,
    split: str | float | SplitOptions | None = "auto",
    face_check: bool = True,
) -> BuildReport:
    """Build (or resume, or confirm) the corpus of ``videos`` in ``out_dir``.

    Parameters
    ----------
    videos : paths of the input clips; observations are named by file stem (``STEM_NNN`` when split).
    out_dir : corpus directory to create.
    align_dir : folder holding GRID-style ``STEM.align`` word alignments.
    landmarker : ``"dlib"`` (pretrained detector, tracked) or ``"dsm"`` (the thesis's
        downhill-simplex tracker: refines the detector's output, or with
        ``seed_landmarks`` tracks on its own from a few labelled frames).
    jobs : worker processes for landmarking.
    seed_landmarks : landmark CSV file or folder of ``.pts`` files (``--landmarker dsm``).
    store_frames : also store every decoded frame in ``frames.npy`` (large).
    client : a ``dask.distributed.Client`` (or ``hierface.cluster.dask_run.SYNC``): landmark the units as tasks on its workers (one task
        per unit; each worker loads the predictor once; a unit lost with its worker is retried;
        finished units are kept, so a rerun resumes). ``jobs`` is then unused.
    split : how clips become observations (:mod:`hierface.corpus.split`): ``"auto"``
        (long clips are cut at pauses), ``"none"`` (one observation per clip) or a
        length in seconds.
    face_check : detect the face on a few sampled frames first and refuse faces the
        hierarchy cannot model (:func:`hierface.corpus.precheck.check_inputs`).
    """
    t_start = time.perf_counter()
    if landmarker not in LANDMARKERS:
        raise CorpusError(f"unknown landmarker {landmarker!r}; choose one of {', '.join(LANDMARKERS)}")
    if seed_landmarks is not None and landmarker != "dsm":
        raise CorpusError("--seed-landmarks is only used with --landmarker dsm")
    jobs = max(1, int(jobs))
    out = Path(out_dir)
    videos = [Path(v) for v in videos]
    align_path = Path(align_dir) if align_dir is not None else None
    if align_path is not None and not align_path.is_dir():
        raise CorpusError(f"{align_path}: --align-dir is not a directory")

    split_options = split if isinstance(split, SplitOptions) else parse_split(split)
    infos = check_inputs(videos, face_frames=FACE_FRAMES if face_check else 0).clips
    alignments = _read_alignments(videos, infos, align_path)
    sha1s = [sha1_of_file(p) for p in videos]
    settings = BuildSettings(
        landmarker=landmarker, redetect_every=redetect_every, upsample=upsample,
        seed_landmarks_sha1=_seed_sha1(seed_landmarks),
    )
    identity = {"sources": sha1s, "settings": settings.to_dict(), "store_frames": store_frames}
    if landmarker == "dsm":
        identity["dsm_options"] = dict(sorted((dsm_options or {}).items()))
    inputs = _input_record(videos, sha1s, align_path, seed_landmarks, split_options)

    manifest_path = out / "manifest.json"
    work = out / "work"
    reuse_landmarks = False
    if manifest_path.exists():
        existing = read_json(manifest_path)
        keep = _reusable_sources(existing, identity, videos, out)
        if len(keep) == len(videos) and _content(existing.get("inputs", {})) == _content(inputs):
            log.info("%s is up to date; nothing to do", out)
            return BuildReport(Corpus(out), False, time.perf_counter() - t_start, 0)
        if landmarker == "dsm" and len(keep) < len(videos):
            raise CorpusError(f"{out}: a video changed and --landmarker dsm refines the whole corpus together; "
                              "build into a new --out folder")
        log.warning("%s: %s changed since the corpus was built; rebuilding %s", out,
                    _changed_inputs(existing.get("inputs", {}), inputs),
                    "its observations (landmarks kept)" if len(keep) == len(videos) else
                    f"the landmarks of {len(videos) - len(keep)} video(s) and the observations")
        _landmarks_to_units(Corpus(out), videos, sha1s, infos, work, unit_frames, keep=keep)
        reuse_landmarks = len(keep) == len(videos)
    elif out.exists() and not out.is_dir():
        raise CorpusError(f"{out} exists and is not a folder; choose a new --out folder")
    elif out.exists() and any(out.iterdir()) and not (out / "work").exists():
        raise CorpusError(f"{out} exists and is not a corpus folder; choose a new --out folder")
    # every check has passed: only now is anything written (a refused build leaves nothing behind)
    work.mkdir(parents=True, exist_ok=True)
    state_path = work / "build_state.json"
    if state_path.exists():
        if read_json(state_path) != identity:
            raise CorpusError(
                f"{out} holds an unfinished build of a different corpus; use another --out folder or delete it"
            )
        log.info("resuming the unfinished build in %s", out)
    else:
        write_json(state_path, identity)

    # -- landmarks, per unit, resumable ---------------------------------------------
    units = _plan_units(videos, sha1s, infos, work, unit_frames)
    todo = [u for u in units if not Path(u.out_file).exists()]
    done_frames = 0
    t_lm = time.perf_counter()
    if todo:
        est_total = sum(int(round((i.duration_s or 0) * float(i.fps))) for i in infos)
        log.info("landmarking %d of %d unit(s) with %d job(s)", len(todo), len(units), jobs)
        with _progress(est_total, "landmarks", progress) as bar:
            bar.update(est_total - sum(_unit_estimate(u, infos) for u in todo))
            with _sigterm_as_interrupt():
                run = _run_units(todo, jobs, redetect_every, upsample) if client is None else \
                    _run_units_on_cluster(client, todo, redetect_every, upsample)
                for _, n in run:
                    done_frames += n
                    bar.update(n)
    t_lm = time.perf_counter() - t_lm

    # -- assemble ----------------------------------------------------------------------
    per_source: list[list[dict]] = [[] for _ in videos]
    for u in units:
        arrays = read_npz(u.out_file)
        per_source[u.source_index].append(arrays)
    arrays: dict[str, list[np.ndarray]] = {k: [] for k in ("landmarks", "confidence", "no_face", "n_faces", "detected", "box")}
    sources: list[Source] = []
    observations: list[Observation] = []
    audio_chunks: list[np.ndarray] = []
    frame_offset = sample_offset = 0
    audio_rate = infos[0].audio_rate
    for k, (path, sha1, parts) in enumerate(zip(videos, sha1s, per_source)):
        parts.sort(key=lambda a: int(a["start"]))
        n_frames = 0
        for a in parts:
            if int(a["start"]) != n_frames:
                raise CorpusError(f"{path}: landmark checkpoints do not line up; delete {work} and rebuild")
            n_frames += len(a["landmarks"])
            for key in arrays:
                arrays[key].append(a[key])
        audio, rate = media.read_audio(path)
        if rate != audio_rate:
            raise CorpusError(f"{path}: decoded audio rate {rate} Hz differs from {audio_rate} Hz")
        audio_chunks.append(audio)
        duration = n_frames / float(infos[k].fps)
        words = alignments[k]
        if words is not None:
            check_fits(words, duration_s=duration, path=align_path / f"{path.stem}.align")
        sources.append(Source(str(path.resolve()), sha1, path.stat().st_size, n_frames, frame_offset, len(audio), sample_offset))
        segments = plan_split(audio, rate, duration_s=duration, options=split_options)
        observations += _observations_of(k, path.stem, segments, words, fps=float(infos[k].fps), rate=rate,
                                         n_frames=n_frames, n_samples=len(audio), frame_offset=frame_offset,
                                         sample_offset=sample_offset)
        frame_offset += n_frames
        sample_offset += len(audio)

    lm = {k: np.concatenate(v) for k, v in arrays.items()}
    _report_faces(lm, sources, videos)
    if landmarker == "dsm" and not reuse_landmarks:
        from hierface.corpus.dsm_pass import run_dsm_pass

        lm = run_dsm_pass(videos, sources, lm, seed_landmarks=seed_landmarks, work=work,
                          progress=progress, options=dsm_options or {})
    lm["unusable"] = frame_quality(lm["landmarks"], lm["no_face"])
    turned_or_off = {k: v for k, v in count_reasons(lm["unusable"]).items() if k != REASONS[1]}
    if turned_or_off:
        log.warning("%s: flagged and left out of training", ", ".join(f"{v} frame(s) {k}" for k, v in turned_or_off.items()))

    write_npz(out / "landmarks.npz", lm)
    write_json(out / "observations.json", {"observations": [o.to_dict() for o in observations]})
    _write_audio(out / "audio.flac", np.concatenate(audio_chunks), audio_rate)
    if store_frames:
        _store_frames(out / "frames.npy", videos, frame_offset, infos[0], progress)

    no_face = lm["no_face"]
    manifest = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "created_by": f"hierface {__version__}",
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "identity": identity,
        "inputs": inputs,
        "split": {**split_options.to_dict(),
                  "observations_per_source": [sum(1 for o in observations if o.source == k) for k in range(len(videos))]},
        "sources": [s.to_dict() for s in sources],
        "fps": float(infos[0].fps),
        "fps_fraction": [infos[0].fps.numerator, infos[0].fps.denominator],
        "frame_size": [infos[0].width, infos[0].height],
        "audio_sample_rate": audio_rate,
        "audio_note": "mono (mean of the source channels), native rate, not resampled; 16-bit FLAC",
        "n_frames": frame_offset,
        "n_audio_samples": sample_offset,
        "n_observations": len(observations),
        "landmark_scheme": "ibug68",
        "landmarker": settings.to_dict(),
        "n_frames_without_face": int(no_face.sum()),
        "n_frames_multiple_faces": int((lm["n_faces"] > 1).sum()),
        "n_frames_unusable": int((lm["unusable"] > 0).sum()),
        "unusable_frames": count_reasons(lm["unusable"]),
        "mean_confidence": float(np.nanmean(np.where(no_face, np.nan, lm["confidence"]))) if (~no_face).any() else 0.0,
        "timing_s": {"landmarks": round(t_lm, 3), "total": round(time.perf_counter() - t_start, 3)},
    }
    write_json(manifest_path, manifest)
    shutil.rmtree(work, ignore_errors=True)
    return BuildReport(Corpus(out), True, time.perf_counter() - t_start, done_frames)


def _observations_of(source: int, stem: str, segments: Sequence[Segment], words: list[AlignedWord] | None, *,
                     fps: float, rate: int, n_frames: int, n_samples: int, frame_offset: int,
                     sample_offset: int) -> list[Observation]:
    """The observations of one source: one per segment, named ``STEM`` (whole clip) or ``STEM_NNN``."""
    out = []
    for j, seg in enumerate(segments):
        f0 = min(n_frames, int(round(seg.start_s * fps)))
        f1 = n_frames if seg.stop_s * fps >= n_frames - 0.5 else min(n_frames, int(round(seg.stop_s * fps)))
        if f1 <= f0:
            continue
        s0 = min(n_samples, int(round(f0 / fps * rate)))
        s1 = n_samples if f1 == n_frames else min(n_samples, int(round(f1 / fps * rate)))
        mine = words_in(words, f0 / fps, f1 / fps) if len(segments) > 1 else words
        out.append(Observation(
            name=stem if len(segments) == 1 else f"{stem}_{j:03d}", source=source,
            frame_start=frame_offset + f0, frame_stop=frame_offset + f1,
            sample_start=sample_offset + s0, sample_stop=sample_offset + s1,
            transcript=transcript(mine) if mine else "", words=tuple(mine or ()),
        ))
    return out


def _file_record(path: Path) -> dict:
    st = path.stat()
    return {"path": str(path.resolve()), "size": st.st_size, "sha1": sha1_of_file(path)}


def _input_record(videos: Sequence[Path], sha1s: Sequence[str], align_dir: Path | None, seed_landmarks,
                  split_options: SplitOptions) -> dict:
    """What each input that shapes the corpus was: videos, alignment files, seed landmarks (path, size,
    content hash) and the observation options."""
    rec: dict = {
        "videos": [{"path": str(p.resolve()), "size": p.stat().st_size, "sha1": h} for p, h in zip(videos, sha1s)],
        "alignments": {},
        "split": split_options.to_dict(),
    }
    if align_dir is not None:
        for p in videos:
            f = align_dir / f"{p.stem}.align"
            rec["alignments"][p.stem] = _file_record(f) if f.exists() else None
    if seed_landmarks is not None:
        seed = Path(seed_landmarks)
        files = sorted(seed.glob("*.pts")) if seed.is_dir() else [seed]
        rec["seed_landmarks"] = [_file_record(f) for f in files]
    return rec


def _content(record: dict) -> dict:
    """An input record without the alignment and seed files' paths: moving a file does not change the corpus."""
    def strip(entry):
        return None if entry is None else {k: v for k, v in entry.items() if k != "path"}

    out = dict(record)
    out["alignments"] = {k: strip(v) for k, v in record.get("alignments", {}).items()}
    if "seed_landmarks" in record:
        out["seed_landmarks"] = [strip(e) for e in record["seed_landmarks"]]
    return out


def _changed_inputs(old: dict, new: dict) -> str:
    """A short description of what differs between two input records."""
    old, new = _content(old), _content(new)
    parts = []
    old_al, new_al = old.get("alignments", {}), new.get("alignments", {})
    changed = sorted(k for k in set(old_al) | set(new_al) if old_al.get(k) != new_al.get(k))
    if changed:
        parts.append(f"the alignment of {len(changed)} clip(s) ({', '.join(changed[:3])})")
    if old.get("split") != new.get("split"):
        parts.append("the --split option")
    for key in ("videos", "seed_landmarks"):
        if old.get(key) != new.get(key):
            parts.append(f"the {key.replace('_', ' ')} record")
    return " and ".join(parts) or "the input record"


def _reusable_sources(existing: dict, identity: dict, videos: Sequence[Path], out: Path) -> list[int]:
    """Indices of the sources whose landmarks a finished corpus can give back.

    The corpus must have the same landmarker settings and the same video paths in the same order
    (or exactly the same videos); otherwise it is a different corpus and is refused.
    """
    # corpora built before the per-input record kept only whether alignments were used ("align")
    old = {k: v for k, v in existing.get("identity", {}).items() if k != "align"}
    old_sha1s = old.get("sources", [])
    old_paths = [v.get("path") for v in existing.get("inputs", {}).get("videos", [])]
    same_settings = {k: v for k, v in old.items() if k != "sources"} == \
        {k: v for k, v in identity.items() if k != "sources"}
    same_videos = old_sha1s == identity["sources"] or old_paths == [str(p.resolve()) for p in videos]
    if not (same_settings and same_videos):
        raise CorpusError(
            f"{out} already holds a different corpus (other videos or settings); "
            "choose a new --out folder or delete the old one"
        )
    return [k for k, h in enumerate(identity["sources"]) if k < len(old_sha1s) and old_sha1s[k] == h]


def _landmarks_to_units(corpus: Corpus, videos: Sequence[Path], sha1s: Sequence[str], infos, work: Path,
                        unit_frames: int, *, keep: Sequence[int]) -> None:
    """Write a finished corpus's landmarks of sources ``keep`` back as finished units (to re-assemble
    without landmarking them again)."""
    lm = corpus.landmark_arrays()
    work.mkdir(parents=True, exist_ok=True)
    for unit in _plan_units(videos, sha1s, infos, work, unit_frames):
        if unit.source_index not in keep:
            continue
        src = corpus.sources[unit.source_index]
        stop = src.n_frames if unit.stop is None else min(unit.stop, src.n_frames)
        sl = slice(src.frame_offset + unit.start, src.frame_offset + stop)
        write_npz(unit.out_file, {**{key: np.asarray(a[sl]) for key, a in lm.items()}, "start": np.array(unit.start)},
                  compress=False)


def _unit_estimate(unit: _Unit, infos) -> int:
    info = infos[unit.source_index]
    total = int(round((info.duration_s or 0) * float(info.fps)))
    stop = total if unit.stop is None else min(unit.stop, total)
    return max(0, stop - unit.start)


def _run_units(units: Sequence[_Unit], jobs: int, redetect_every: int, upsample: int):
    if jobs == 1:
        _make_landmarker(redetect_every, upsample)
        for u in units:
            yield _landmark_unit(u)
        return
    from hierface.cluster.budget import threads_per_job

    ctx = mp.get_context("spawn")
    pool = cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_init_worker,
                                  initargs=(redetect_every, upsample, threads_per_job(jobs)))
    try:
        # workers are started by the first submits; started with SIGINT ignored they inherit that, so a Ctrl-C
        # to the process group during their start-up gives no traceback (the main process stops them)
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if _in_main_thread() else None
        try:
            futures = [pool.submit(_landmark_unit, u) for u in units]
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
        for fut in cf.as_completed(futures):
            yield fut.result()
    except BaseException:
        # interrupted (Ctrl-C, SIGTERM) or failed: stop the workers now; finished units are already saved
        _stop_workers(pool)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _stop_workers(pool: cf.ProcessPoolExecutor) -> None:
    """Terminate a pool's worker processes and wait for them (no orphans, no worker tracebacks)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for proc in procs:
        if proc.is_alive():
            proc.terminate()
    for proc in procs:
        proc.join(timeout=5)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=5)


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises KeyboardInterrupt in the main thread (like Ctrl-C), so clean-up runs."""
    if not _in_main_thread():
        yield
        return

    def handler(signum, frame):  # noqa: ARG001
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def landmark_unit_task(unit: _Unit, redetect_every: int, upsample: int) -> tuple[str, int]:
    """A cluster task: landmark one unit, loading the worker process's predictor on first use."""
    if _WORKER_LANDMARKER is None or _WORKER_SETTINGS != (redetect_every, upsample):
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=1)  # for the life of the worker process (tasks run in its threads: no signals here)
        _make_landmarker(redetect_every, upsample)
    return _landmark_unit(unit)


def _run_units_on_cluster(client, units: Sequence[_Unit], redetect_every: int, upsample: int):
    from dask import delayed

    from hierface.cluster.dask_run import as_completed_results

    tasks = [delayed(landmark_unit_task, pure=False)(u, redetect_every, upsample,
                                                     dask_key_name=f"hierface-landmarks-{Path(u.out_file).stem}")
             for u in units]
    yield from as_completed_results(client, tasks, retries=2)


def _seed_sha1(seed_landmarks) -> str | None:
    if seed_landmarks is None:
        return None
    p = Path(seed_landmarks)
    if p.is_dir():
        import hashlib

        h = hashlib.sha1()
        for f in sorted(p.glob("*.pts")):
            h.update(f.name.encode())
            h.update(f.read_bytes())
        return h.hexdigest()
    if not p.exists():
        raise CorpusError(f"{p}: seed landmark file not found")
    return sha1_of_file(p)


def _report_faces(lm: dict, sources: Sequence[Source], videos: Sequence[Path]) -> None:
    no_face = lm["no_face"]
    if no_face.any():
        bad = [videos[k].name for k, s in enumerate(sources) if no_face[s.frame_offset:s.frame_offset + s.n_frames].any()]
        log.warning("%d frame(s) have no face (flagged in the corpus), in %s", int(no_face.sum()), ", ".join(bad[:5]))
    multi = int((lm["n_faces"] > 1).sum())
    if multi:
        log.warning("%d detection(s) saw several faces; the largest was landmarked (recorded as n_faces)", multi)


def _write_audio(path: Path, audio: np.ndarray, rate: int) -> None:
    import soundfile as sf

    from hierface.io.files import atomic_path

    with atomic_path(path) as tmp:
        sf.write(str(tmp), np.clip(audio, -1.0, 1.0), rate, subtype="PCM_16", format="FLAC")


def _store_frames(path: Path, videos: Sequence[Path], n_frames: int, info, progress: bool) -> None:
    from hierface.io.files import atomic_path

    with atomic_path(path, suffix=".npy") as tmp:
        arr = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=(n_frames, info.height, info.width, 3))
        i = 0
        with _progress(n_frames, "frames", progress) as bar:
            for v in videos:
                for frame in media.iter_frames(v):
                    arr[i] = frame
                    i += 1
                    bar.update(1)
        arr.flush()
        del arr


