"""Tests of the synthetic speaker corpus generator (about 6 s of speech)."""

from __future__ import annotations

import argparse
import json

import av
import numpy as np
import pytest

from hierface.io.files import read_json, read_npz
from hierface.synthspeaker import generate_speaker
from hierface.synthspeaker.face import detect_landmarks

MINUTES = 0.1  # ~6 s


@pytest.fixture(scope="module")
def gen(tmp_path_factory):
    return generate_speaker(tmp_path_factory.mktemp("spk"), minutes=MINUTES, seed=11, progress=False)


def _decode(path):
    with av.open(str(path)) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    with av.open(str(path)) as c:
        a = c.streams.audio[0]
        dur = float(a.duration * a.time_base)
        codecs = (c.streams.video[0].codec_context.name, a.codec_context.name)
    return frames, dur, codecs


def _gap(lm):
    return (lm[..., [67, 66, 65], 1] - lm[..., [61, 62, 63], 1]).mean(-1)


def test_files_and_shapes(gen):
    man = read_json(gen.manifest)
    truth = read_npz(gen.truth)
    assert man["format"] == "hierface-synth-speaker" and man["version"] == 1
    assert man["fps"] == 25 and man["size"] == [360, 288] and man["audio_rate"] == 22050
    F = gen.n_frames
    assert 5.0 <= gen.duration <= 14.0
    assert truth["landmarks"].shape == (F, 68, 2) and truth["landmarks"].dtype == np.float32
    assert truth["mouth"].shape == (F, 6)
    assert truth["viseme"].shape == truth["phoneme"].shape == truth["blink"].shape == (F,)
    assert truth["clip_frames"].sum() == F
    assert len(man["clips"]) == len(gen.clips) == len(gen.alignments) == len(truth["clip_frames"])
    assert np.all(np.diff(truth["phoneme_start"]) >= 0)


def test_joined_video_frame_count_and_audio_length(gen):
    frames, dur, codecs = _decode(gen.video)
    assert codecs == ("h264", "aac")
    assert len(frames) == gen.n_frames
    assert frames[0].shape == (288, 360, 3)
    assert dur == pytest.approx(gen.n_frames / 25, abs=0.05)


def test_clips_and_alignments(gen):
    truth = read_npz(gen.truth)
    man = read_json(gen.manifest)
    for k, (clip, align) in enumerate(zip(gen.clips, gen.alignments)):
        frames, dur, _ = _decode(clip)
        n = int(truth["clip_frames"][k])
        assert len(frames) == n
        assert dur == pytest.approx(n / 25, abs=0.05)
        rows = [line.split() for line in align.read_text().splitlines()]
        starts = [int(r[0]) for r in rows]
        ends = [int(r[1]) for r in rows]
        assert starts[0] == 0 and ends[-1] == round(n / 25 * 25000)
        assert starts[1:] == ends[:-1]  # contiguous
        assert all(e > s for s, e in zip(starts, ends))
        assert rows[0][2] == "sil" and rows[-1][2] == "sil"
        words = [r[2] for r in rows if r[2] != "sil"]
        assert words == [w[0].lower().strip(",.?") for w in man["clips"][k]["words"]]


def test_same_seed_same_output_other_seed_differs(gen, tmp_path):
    again = generate_speaker(tmp_path / "a", minutes=MINUTES, seed=11, progress=False)
    t1, t2 = read_npz(gen.truth), read_npz(again.truth)
    assert t1.keys() == t2.keys()
    for key in t1:
        np.testing.assert_array_equal(t1[key], t2[key], err_msg=key)
    f1, _, _ = _decode(gen.clips[0])
    f2, _, _ = _decode(again.clips[0])
    np.testing.assert_array_equal(f1[len(f1) // 2], f2[len(f2) // 2])
    with av.open(str(gen.clips[0])) as c1, av.open(str(again.clips[0])) as c2:
        a1 = np.concatenate([f.to_ndarray().ravel() for f in c1.decode(audio=0)])
        a2 = np.concatenate([f.to_ndarray().ravel() for f in c2.decode(audio=0)])
    np.testing.assert_array_equal(a1, a2)
    other = generate_speaker(tmp_path / "b", minutes=MINUTES, seed=12, progress=False)
    assert other.texts != gen.texts


def test_mouth_opens_at_open_vowels_and_closes_at_bilabials(gen):
    truth = read_npz(gen.truth)
    names = list(truth["viseme_names"])
    gap = _gap(truth["landmarks"])
    vis = truth["viseme"]
    open_ = gap[vis == names.index("open")]
    bil = gap[vis == names.index("bilabial")]
    rest = gap[vis == names.index("rest")]
    assert len(open_) and len(bil)
    assert np.median(open_) > 5.0
    assert np.median(bil) < 0.5
    assert np.median(open_) > np.median(bil) + 5
    # silences at the clip ends are closed
    starts = truth["clip_start"]
    assert np.all(gap[starts] < 0.5)
    assert np.median(rest) < np.median(open_)
    # at each bilabial segment's middle the lips meet
    t = (truth["phoneme_start"] + truth["phoneme_end"]) / 2
    lab = truth["phoneme_label"]
    mids = [int(round(x * 25)) for x, p in zip(t, lab) if p in ("p", "b", "m")]
    assert mids
    assert np.mean(gap[mids] < 1.0) >= 0.8


def test_dlib_recovers_true_landmarks_on_generated_frames(gen):
    truth = read_npz(gen.truth)
    frames, _, _ = _decode(gen.video)
    gap = _gap(truth["landmarks"])
    picks = [int(np.argmax(gap)), int(np.argmin(gap)), len(frames) // 3, 2 * len(frames) // 3]
    errs = [np.linalg.norm(detect_landmarks(frames[i]) - truth["landmarks"][i], axis=1).mean() for i in picks]
    print("dlib mean landmark error (px):", np.round(errs, 2))
    assert np.mean(errs) < 2.5


def test_cli_command(tmp_path, capsys):
    from hierface.commands import synth_cmd

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    synth_cmd.register(sub)
    args = parser.parse_args(["synth-speaker", "--out", str(tmp_path / "o"), "--minutes", "0.04", "--seed", "3",
                              "--format", "json"])
    assert args.func(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_frames"] > 0
    assert (tmp_path / "o" / "speaker.mp4").exists() and (tmp_path / "o" / "manifest.json").exists()
