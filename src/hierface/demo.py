"""The main job on a built-in default: ``make demo`` / ``hierface demo``.

With ``--video`` it runs on the user's own recording. Without it, it makes a
speaker with the built-in synthetic-speaker generator (no data needed). The
pipeline grows stage by stage; each stage that exists runs, and the report
says which ran.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Sequence

from hierface.errors import HierfaceError

log = logging.getLogger(__name__)


def _synthetic_clips(out: Path, *, minutes: float, seed: int) -> tuple[list[Path], Path | None]:
    try:
        from hierface.synthspeaker.generate import generate_speaker
    except ImportError as exc:  # pragma: no cover - only while the generator is absent
        raise HierfaceError(
            "the built-in synthetic speaker is not available in this version; run "
            "`make demo VIDEO=your_clip.mp4` on a recording of your own"
        ) from exc
    speaker = generate_speaker(out / "speaker", minutes=minutes, seed=seed)
    clips = sorted((out / "speaker" / "clips").glob("*.mp4"))
    align_dir = out / "speaker" / "clips" if any((out / "speaker" / "clips").glob("*.align")) else None
    del speaker
    return clips, align_dir


def run_demo(out_dir: str | os.PathLike, *, videos: Sequence[str | os.PathLike] = (), minutes: float = 1.5,
             seed: int = 0, jobs: int = 2, progress: bool = True) -> Path:
    """Run every available stage and write ``OUT/report.md``; return its path."""
    from hierface.corpus.build import build_corpus
    from hierface.corpus.show import show_frame

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["# hierface demo", ""]
    t0 = time.perf_counter()
    if videos:
        clips, align_dir, source = [Path(v) for v in videos], None, "your video(s)"
    else:
        clips, align_dir = _synthetic_clips(out, minutes=minutes, seed=seed)
        source = f"the built-in synthetic speaker ({minutes:g} min, seed {seed})"
    lines += [f"Input: {source}, {len(clips)} clip(s).", ""]

    report = build_corpus(clips, out / "corpus", align_dir=align_dir, jobs=jobs, progress=progress)
    corpus = report.corpus
    info = corpus.info()
    lines += [
        "## Acquire: corpus",
        "",
        f"- {info['n_observations']} observations, {info['n_frames']} frames at {info['fps']:g} fps "
        f"({info['duration_s']:.1f} s), {info['frame_size'][0]}x{info['frame_size'][1]}",
        f"- audio {info['audio_sample_rate']} Hz mono",
        f"- frames without a face: {info['n_frames_without_face']}; mean landmark confidence {info['mean_confidence']:.2f}",
        f"- built in {report.seconds:.1f} s ({report.frames_per_second:.0f} frames/s)" if report.did_work else "- up to date",
        "",
    ]
    for k, idx in enumerate(sorted({0, corpus.n_frames // 2, corpus.n_frames - 1})):
        png = out / f"landmarks_{k}.png"
        show_frame(corpus, idx, png)
        lines.append(f"![frame {idx}]({png.name})")
    lines += ["", "Later stages (train, animate, evaluate) are added to this demo as they land.", "",
              f"Total time {time.perf_counter() - t0:.1f} s."]
    report_path = out / "report.md"
    report_path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return report_path
