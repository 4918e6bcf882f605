"""One long recording (the GRID dev clips joined) becomes many observations; rebuilds follow changed inputs."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hierface.corpus import build as build_mod
from hierface.corpus.alignment import AlignedWord, parse_align
from hierface.corpus.build import build_corpus
from hierface.io import media
from tests.media_helpers import join_clips


@pytest.fixture(scope="module")
def dev_clips(shared_data) -> list[Path]:
    return sorted((shared_data / "grid_s1" / "dev").glob("*.mpg"))


@pytest.fixture(scope="module")
def long_recording(dev_clips, tmp_path_factory) -> tuple[Path, list[AlignedWord], list[float]]:
    """The 20 dev clips as one ~60-s recording, its joined word alignment and each clip's start time."""
    d = tmp_path_factory.mktemp("long")
    video = join_clips(dev_clips, d / "talk.mp4")
    words, starts, t = [], [], 0.0
    for clip in dev_clips:
        starts.append(t)
        words += [AlignedWord(w.word, w.start_s + t, w.end_s + t) for w in parse_align(clip.with_suffix(".align"))]
        t += media.probe(clip).n_frames / 25.0
    align = d / "align"
    align.mkdir()
    (align / "talk.align").write_text("".join(f"{round(w.start_s * 25000)} {round(w.end_s * 25000)} {w.word}\n"
                                              for w in words))
    return video, words, starts


@pytest.fixture(scope="module")
def long_corpus(long_recording, tmp_path_factory):
    video, _, _ = long_recording
    out = tmp_path_factory.mktemp("long_corpus") / "c"
    return build_corpus([video], out, align_dir=video.parent / "align", jobs=2, progress=False).corpus


def test_long_recording_is_split_into_utterances(long_corpus, long_recording):
    video, words, starts = long_recording
    obs = long_corpus.observations
    assert 12 <= len(obs) <= 24
    assert all(0.8 <= o.n_frames / 25 <= 8.5 for o in obs)
    assert all(a.frame_stop <= b.frame_start for a, b in zip(obs, obs[1:]))
    # no cut runs through a word: every real word of the recording is in exactly one observation
    real = [w.word for w in words if not w.is_silence]
    assert " ".join(o.transcript for o in obs).split() == real
    # word times are relative to their observation and match the joined alignment
    for o in obs:
        t0 = o.frame_start / 25
        for w in o.words:
            if not w.is_silence:
                match = [x for x in words if x.word == w.word and abs(x.end_s - (w.end_s + t0)) < 0.05
                         and (abs(x.start_s - (w.start_s + t0)) < 0.05 or (w.start_s == 0 and x.start_s < t0))]
                assert match, (o.name, w)
    info = long_corpus.info()
    assert info["split"]["mode"] == "auto" and info["split"]["observations_per_source"] == [len(obs)]
    # audio and frames of an observation line up
    for o in obs[:3]:
        assert (o.sample_stop - o.sample_start) / long_corpus.audio_sample_rate == pytest.approx(o.n_frames / 25, abs=0.05)


def test_corrected_alignment_is_used_on_rebuild_without_landmarking(long_corpus, long_recording, tmp_path,
                                                                    monkeypatch):
    video, words, _ = long_recording
    out = tmp_path / "c"
    shutil.copytree(long_corpus.root, out)
    align = tmp_path / "align"
    align.mkdir()
    text = (video.parent / "align" / "talk.align").read_text()
    (align / "talk.align").write_text(text)
    first = build_corpus([video], out, align_dir=align, progress=False)
    assert not first.did_work  # same inputs (the alignment's content, not its folder, is recorded)
    first_word = next(w.word for w in words if not w.is_silence)
    (align / "talk.align").write_text(text.replace(f" {first_word}\n", " corrected\n", 1))
    monkeypatch.setattr(build_mod, "_run_units", lambda *a, **k: pytest.fail("landmarked again"))
    report = build_corpus([video], out, align_dir=align, progress=False)
    assert report.did_work
    assert report.corpus.observations[0].transcript.split()[0] == "corrected"
    np.testing.assert_array_equal(report.corpus.landmarks, long_corpus.landmarks)
    again = build_corpus([video], out, align_dir=align, split="none", progress=False).corpus
    assert len(again.observations) == 1 and again.info()["split"]["mode"] == "none"


def _group_alive(pgid: int) -> list[int]:
    alive = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[2]) == pgid and fields[0] != "Z":
                alive.append(int(d.name))
    return alive


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_during_build_stops_workers_and_rerun_completes(sig, grid_clips, grid_train, tmp_path):
    # six clips on two workers: the signal comes when the first clip is finished, with at least four
    # still to do, however fast or loaded the machine is
    clips = list(grid_clips) + [p for p in sorted(grid_train.glob("*.mpg")) if p not in grid_clips][:3]
    out = tmp_path / "c"
    cmd = [sys.executable, "-m", "hierface.cli", "-q", "corpus", "build", *map(str, clips), "--out", str(out),
           "--jobs", "2"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    # a test run started in the background (``make test &``, nohup) ignores SIGINT, and so would the build it
    # starts: give the build the default SIGINT of a terminal, as a user's Ctrl-C finds it
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and not any((out / "work").glob("lm_*.npz")):
        time.sleep(0.02)
    assert proc.poll() is None, "the build finished before it could be interrupted"
    os.killpg(proc.pid, sig) if sig == signal.SIGINT else proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode != 0
    assert "Traceback" not in err and err.strip().count("\n") == 0 and "interrupted" in err
    time.sleep(0.5)
    assert _group_alive(proc.pid) == []
    assert not (out / "manifest.json").exists()
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    reference = build_corpus(clips, tmp_path / "ref", jobs=1, progress=False).corpus
    from hierface.corpus.store import Corpus

    c = Corpus(out)
    np.testing.assert_array_equal(c.landmarks, reference.landmarks)
    assert [o.to_dict() for o in c.observations] == [o.to_dict() for o in reference.observations]


def test_train_refuses_a_corpus_too_short_for_the_speech_models_at_once(grid_clips, tmp_path, capsys):
    from hierface.cli import main

    corpus = tmp_path / "one"
    build_corpus(grid_clips[:1], corpus, progress=False)
    t = time.perf_counter()
    assert main(["-q", "train", str(corpus), "--out", str(tmp_path / "m")]) != 0
    assert time.perf_counter() - t < 10
    err = capsys.readouterr().err
    assert err.count("hierface: error:") == 1 and "--split" in err and "Traceback" not in err
    assert not (tmp_path / "m").exists()


def test_cli_info_reports_the_split(long_corpus, capsys):
    from hierface.cli import main

    assert main(["corpus", "info", str(long_corpus.root)]) == 0
    out = capsys.readouterr().out
    assert f"1 of 1 clip(s) split, {len(long_corpus.observations)} observations" in out


def test_a_replaced_video_is_landmarked_again_alone(grid_clips, shared_data, tmp_path, monkeypatch):
    clips = []
    for c in grid_clips:
        shutil.copy(c, tmp_path / c.name)
        clips.append(tmp_path / c.name)
    out = tmp_path / "c"
    first = build_corpus(clips, out, jobs=1, progress=False).corpus
    other = sorted((shared_data / "grid_s1" / "dev").glob("*.mpg"))[0]
    shutil.copy(other, clips[1])  # the same path, new content
    real, calls = build_mod._landmark_unit, []
    monkeypatch.setattr(build_mod, "_landmark_unit", lambda u: (calls.append(u.path), real(u))[1])
    again = build_corpus(clips, out, jobs=1, progress=False)
    assert again.did_work and calls == [str(clips[1])]
    c = again.corpus
    s0, s1 = c.sources[0], c.sources[1]
    np.testing.assert_array_equal(c.landmarks[:s0.n_frames], first.landmarks[:s0.n_frames])
    alone = build_corpus([other], tmp_path / "alone", jobs=1, progress=False).corpus
    np.testing.assert_array_equal(c.landmarks[s1.frame_offset:s1.frame_offset + s1.n_frames], alone.landmarks)
    assert c.sources[1].sha1 != first.sources[1].sha1


def test_a_corpus_from_before_the_input_record_is_updated_not_refused(grid_clips, tmp_path, monkeypatch):
    from hierface.io.files import read_json, write_json

    out = tmp_path / "c"
    build_corpus(grid_clips[:1], out, align_dir=grid_clips[0].parent, progress=False)
    manifest = read_json(out / "manifest.json")
    manifest["identity"]["align"] = True  # the old identity: alignments used, not which
    del manifest["inputs"]
    write_json(out / "manifest.json", manifest)
    monkeypatch.setattr(build_mod, "_run_units", lambda *a, **k: pytest.fail("landmarked again"))
    report = build_corpus(grid_clips[:1], out, align_dir=grid_clips[0].parent, progress=False)
    assert report.did_work and "inputs" in read_json(out / "manifest.json")
    assert not build_corpus(grid_clips[:1], out, align_dir=grid_clips[0].parent, progress=False).did_work
