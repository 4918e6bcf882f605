"""Building corpora from real GRID clips and from bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from hierface.cli import main
from hierface.corpus import build as build_mod
from hierface.corpus.build import build_corpus
from hierface.corpus.store import Corpus
from hierface.errors import AlignmentError, CorpusError, MediaError
from hierface.io import media
from tests.media_helpers import write_clip


@pytest.fixture(scope="module")
def grid_corpus(grid_clips, tmp_path_factory):
    out = tmp_path_factory.mktemp("corpus") / "c"
    report = build_corpus(grid_clips, out, align_dir=grid_clips[0].parent, jobs=2, progress=False)
    assert report.did_work
    return report.corpus


def test_corpus_contents(grid_corpus, grid_clips):
    c = grid_corpus
    info = c.info()
    n = [media.probe(p).n_frames for p in grid_clips]
    assert info["n_observations"] == len(grid_clips) == info["n_observations_with_transcript"]
    assert info["n_frames"] == sum(n)
    assert info["fps"] == 25.0 and info["frame_size"] == [360, 288]
    assert info["audio_sample_rate"] == 44100 and info["landmark_scheme"] == "ibug68"
    assert info["n_frames_without_face"] == 0
    assert c.landmarks.shape == (sum(n), 68, 2) and c.landmarks.dtype == np.float32
    obs = c.observations[0]
    assert obs.name == grid_clips[0].stem
    assert obs.transcript and obs.words[0].word == "sil"
    assert (obs.frame_start, obs.frame_stop) == (0, n[0])
    # observations tile the frames and the audio
    assert [o.frame_start for o in c.observations[1:]] == [o.frame_stop for o in c.observations[:-1]]
    assert c.observations[-1].sample_stop == len(c.audio)
    for o in c.observations:
        assert abs((o.sample_stop - o.sample_start) / 44100 - o.n_frames / 25) < 0.05
    # lazy frames: global index -> right source frame
    second = c.observations[1]
    np.testing.assert_array_equal(c.frame(second.frame_start + 3), media.read_frame(grid_clips[1], 3))
    frames = list(c.iter_frames(second.frame_start - 2, second.frame_start + 2))
    assert len(frames) == 4
    np.testing.assert_array_equal(frames[2], media.read_frame(grid_clips[1], 0))
    # audio matches the source's
    audio, _ = media.read_audio(grid_clips[1])
    np.testing.assert_allclose(c.observation_audio(second.name), audio, atol=1 / 32768 + 1e-6)
    # small on disk: no pixels stored
    size = sum(p.stat().st_size for p in c.root.iterdir() if p.is_file())
    assert size < 2_000_000
    assert not (c.root / "work").exists()


def test_rebuild_does_no_work_and_different_corpus_is_refused(grid_corpus, grid_clips):
    report = build_corpus(grid_clips, grid_corpus.root, align_dir=grid_clips[0].parent, progress=False)
    assert not report.did_work
    with pytest.raises(CorpusError, match="different corpus"):
        build_corpus(grid_clips[:2], grid_corpus.root, align_dir=grid_clips[0].parent, progress=False)


def test_interrupted_build_resumes_where_it_stopped(grid_clips, tmp_path, monkeypatch):
    out = tmp_path / "c"
    real = build_mod._landmark_unit
    calls = []

    def flaky(unit):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(unit.path)
        return real(unit)

    monkeypatch.setattr(build_mod, "_landmark_unit", flaky)
    with pytest.raises(KeyboardInterrupt):
        build_corpus(grid_clips, out, jobs=1, progress=False)
    assert not (out / "manifest.json").exists()
    assert len(list((out / "work").glob("lm_*.npz"))) == 2
    with pytest.raises(CorpusError, match="not finished"):
        Corpus(out)
    calls.clear()
    monkeypatch.setattr(build_mod, "_landmark_unit", lambda u: (calls.append(u.path), real(u))[1])
    report = build_corpus(grid_clips, out, jobs=1, progress=False)
    assert calls == [str(grid_clips[2])]  # only the unfinished clip was landmarked
    assert report.corpus.n_frames == sum(media.probe(p).n_frames for p in grid_clips)


def test_bad_inputs_fail_before_any_work(grid_clips, tmp_path):
    junk = tmp_path / "junk.mpg"
    junk.write_bytes(b"\x00garbage" * 1000)
    with pytest.raises(MediaError):
        build_corpus([grid_clips[0], junk], tmp_path / "a", progress=False)
    silent = write_clip(tmp_path / "silent.mp4", [media.read_frame(grid_clips[0], 0)] * 5)
    with pytest.raises(MediaError, match="no audio"):
        build_corpus([silent], tmp_path / "b", progress=False)
    # an alignment that belongs to a longer clip
    align_dir = tmp_path / "align"
    align_dir.mkdir()
    (align_dir / f"{grid_clips[0].stem}.align").write_text("0 25000 sil\n25000 200000 bin\n")
    with pytest.raises(AlignmentError, match="another clip"):
        build_corpus([grid_clips[0]], tmp_path / "c", align_dir=align_dir, progress=False)
    not_corpus = tmp_path / "d"
    not_corpus.mkdir()
    (not_corpus / "precious.txt").write_text("keep me")
    with pytest.raises(CorpusError, match="not a corpus"):
        build_corpus([grid_clips[0]], not_corpus, progress=False)
    assert (not_corpus / "precious.txt").read_text() == "keep me"


def test_frames_without_a_face_are_flagged_and_counted(grid_clips, tmp_path):
    frames = list(media.iter_frames(grid_clips[0]))[:20]
    for i in range(8, 12):
        frames[i] = np.full_like(frames[i], 90)  # the face disappears
    audio, _ = media.read_audio(grid_clips[0])
    clip = write_clip(tmp_path / "gap.mp4", frames, audio=audio[: 20 * 44100 // 25])
    c = build_corpus([clip], tmp_path / "c", progress=False).corpus
    assert c.info()["n_frames_without_face"] == 4
    assert c.no_face[8:12].all() and not c.no_face[:8].any() and not c.no_face[12:].any()
    assert np.isnan(c.landmarks[9]).all() and np.isfinite(c.landmarks[12]).all()


def test_cli_info_json_and_show(grid_corpus, tmp_path, capsys):
    assert main(["corpus", "info", str(grid_corpus.root), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    for key in ("n_observations", "n_frames", "fps", "n_frames_without_face", "audio_sample_rate", "landmark_scheme"):
        assert key in info
    png = tmp_path / "f.png"
    assert main(["-q", "corpus", "show", str(grid_corpus.root), "--frame", "5", "--out", str(png)]) == 0
    import cv2

    img = cv2.imread(str(png))
    assert img.shape == (288 * 3, 360 * 3, 3)


def test_cli_errors_are_one_line_without_traceback(tmp_path, capsys):
    assert main(["corpus", "info", str(tmp_path / "missing")]) != 0
    err = capsys.readouterr().err
    assert "hierface: error:" in err and "Traceback" not in err
    shutil.rmtree(tmp_path, ignore_errors=True)


def test_landmark_export_and_import_round_trip(grid_clips, tmp_path):
    c = build_corpus(grid_clips[:1], tmp_path / "c", progress=False).corpus
    csv = tmp_path / "lm.csv"
    assert main(["corpus", "export-landmarks", str(c.root), "--out", str(csv), "--frames", "0-4,10"]) == 0
    pts_dir = tmp_path / "pts"
    assert main(["corpus", "export-landmarks", str(c.root), "--out", str(pts_dir), "--format", "pts",
                 "--frames", "3"]) == 0
    assert (pts_dir / "000003.pts").exists()
    from hierface.landmarks.formats import read_landmark_csv, read_pts

    rows = read_landmark_csv(csv)
    assert sorted(rows) == [0, 1, 2, 3, 4, 10]
    np.testing.assert_allclose(rows[10], c.landmarks[10], atol=1e-3)
    np.testing.assert_allclose(read_pts(pts_dir / "000003.pts"), c.landmarks[3], atol=1e-3)
    # a hand correction moves frame 2's landmarks by 1 px
    from hierface.landmarks.formats import write_landmark_csv

    fixed = tmp_path / "fixed.csv"
    write_landmark_csv(fixed, {2: rows[2] + 1.0})
    assert main(["corpus", "import-landmarks", str(c.root), str(fixed)]) == 0
    c2 = Corpus(c.root)
    np.testing.assert_allclose(c2.landmarks[2], c.landmarks[2] + 1.0, atol=1e-3)
    np.testing.assert_allclose(c2.landmarks[3], c.landmarks[3])
    assert c2.confidence[2] == 1.0 and c2.manifest["landmark_edits"][0]["n_frames"] == 1


@pytest.fixture(scope="module")
def short_clip(grid_clips, tmp_path_factory):
    d = tmp_path_factory.mktemp("short")
    frames = list(media.iter_frames(grid_clips[0]))[20:32]
    audio, _ = media.read_audio(grid_clips[0])
    return write_clip(d / "short.mp4", frames, audio=audio[20 * 1764: 32 * 1764])


def test_dsm_refinement_stays_near_the_detector(short_clip, tmp_path):
    fast = {"r": 9, "k": 1, "patch_step": 3, "max_iter": 60}
    dlib_c = build_corpus([short_clip], tmp_path / "d", progress=False).corpus
    dsm_c = build_corpus([short_clip], tmp_path / "s", landmarker="dsm", dsm_options=fast, progress=False).corpus
    assert dsm_c.manifest["landmarker"]["landmarker"] == "dsm"
    err = np.linalg.norm(dsm_c.landmarks - dlib_c.landmarks, axis=2)
    assert err.mean() < 3.0
    assert not np.array_equal(dsm_c.landmarks, dlib_c.landmarks)  # it really refined


def test_dsm_standalone_from_seed_landmarks(short_clip, tmp_path):
    from hierface.landmarks.formats import write_landmark_csv

    dlib_c = build_corpus([short_clip], tmp_path / "d", progress=False).corpus
    seeds = tmp_path / "seeds.csv"
    write_landmark_csv(seeds, {0: dlib_c.landmarks[0], 6: dlib_c.landmarks[6], 11: dlib_c.landmarks[11]})
    c = build_corpus([short_clip], tmp_path / "s", landmarker="dsm", seed_landmarks=seeds,
                     dsm_options={"r": 9, "k": 1, "patch_step": 3, "max_iter": 60}, progress=False).corpus
    np.testing.assert_allclose(c.landmarks[6], dlib_c.landmarks[6], atol=1e-3)  # seeds kept
    err = np.linalg.norm(c.landmarks - dlib_c.landmarks, axis=2).mean()
    assert err < 3.0
    with pytest.raises(CorpusError, match="only used with --landmarker dsm"):
        build_corpus([short_clip], tmp_path / "x", seed_landmarks=seeds, progress=False)
