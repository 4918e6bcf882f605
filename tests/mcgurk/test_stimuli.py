"""Word clips and stimulus building: onset alignment, MP4 format, real and synthetic stimuli."""

from __future__ import annotations

import json
from collections import Counter

import av
import numpy as np
import pytest

from hierface.cli import main
from hierface.errors import CorpusError, HierfaceError
from hierface.mcgurk.clips import CorpusWords, WordClip, detect_word_bounds
from hierface.mcgurk.stimuli import build_stimuli, dubbed_audio, dubbed_frames, parse_sizes, plan_dub, resize_frame
from hierface.mcgurk.tuples import parse_tuples


def _clip(onset, offset, *, n_frames, fps=25, sr=1000, audio=None):
    frames = [np.full((4, 4, 3), i, np.uint8) for i in range(n_frames)]
    a = audio if audio is not None else np.ones(int(n_frames / fps * sr), np.float32)
    return WordClip("w", frames, None, fps, a, sr, onset, offset)


def test_plan_dub_lines_up_onsets_exactly():
    v = _clip(0.13, 0.43, n_frames=20)  # video word 0.13-0.43 s
    a_sig = np.zeros(1000, np.float32)
    a_sig[250:500] = 1.0  # audio word 0.25-0.50 s, marked by ones
    a = _clip(0.25, 0.50, n_frames=25, audio=a_sig)
    p = plan_dub(v, a, context_s=0.1, lead_in_s=0.3, tail_s=0.2)
    # the video is shifted by a whole number of frames so that its onset falls at or after
    # lead-in + context; the audio onset is put at exactly that time
    assert p.onset_s >= 0.4 - 1e-9 and p.onset_s < 0.4 + 1 / 25
    assert abs((p.onset_s - v.onset_s) * 25 - p.frame_shift) < 1e-9
    frames = dubbed_frames(v.frames, p)
    audio = dubbed_audio(a, p, ramp_s=0.0)
    # the output frame at the onset shows the video frame holding the video word's onset time
    k = int(np.floor(p.onset_s * 25))
    assert frames[k][0, 0, 0] == int(np.floor(v.onset_s * 25)) == 3
    # the audio word's onset sample falls exactly at the stimulus onset
    first = int(np.flatnonzero(audio > 0.5)[0])
    assert first == round(p.onset_s * 1000)
    # longest word (audio, 0.25 s) + context + tail fits; the lead-in holds frame 0
    assert p.duration_s >= p.onset_s + 0.25 + 0.1 + 0.2 - 1e-9
    assert frames[0][0, 0, 0] == 0 and len(frames) == p.n_frames and len(audio) == p.n_samples
    # outside the audio word's window (onset - context .. end + context) there is silence
    assert not audio[: first - 100].any() and not audio[first + 250 + 100 + 1:].any()


def test_sizes_and_resize():
    assert parse_sizes("72x75, 361x289,720X576") == [(72, 75), (361, 289), (720, 576)]
    for bad in ("72", "72x", "1x1", "72x75,72x75"):
        with pytest.raises(HierfaceError):
            parse_sizes(bad)
    f = np.full((288, 360, 3), 200, np.uint8)
    small = resize_frame(f, (72, 75))
    assert small.shape == (75, 72, 3)
    assert small[0, 0].max() == 0 and small[37, 36].min() == 200  # letterboxed, aspect kept
    assert resize_frame(f, (72, 75), fit="stretch")[0, 0].min() == 200


def test_detect_word_bounds():
    sr = 16000
    x = np.zeros(sr, np.float32)
    x[4000:9000] = 0.3 * np.sin(np.arange(5000) / 3)
    on, off = detect_word_bounds(x, sr)
    assert abs(on - 0.25) <= 0.01 and abs(off - 9000 / sr) <= 0.011


@pytest.fixture(scope="module")
def trained(synthetic_corpus, tmp_path_factory):
    out = tmp_path_factory.mktemp("mcg_model") / "m2"
    assert main(["-q", "train", str(synthetic_corpus.root), "--hierarchy", "model2", "--out", str(out),
                 "--states", "20", "--max-components", "150"]) == 0
    return out


def _common_words(corpus, n):
    cnt = Counter(w.word.lower() for o in corpus.observations for w in o.words
                  if w.word.lower() not in ("sil", "sp") and w.end_s - w.start_s > 0.15)
    return [w for w, _ in cnt.most_common(n)]


def test_build_real_and_synthetic_stimuli(trained, synthetic_corpus, tmp_path):
    w1, w2, w3 = _common_words(synthetic_corpus, 3)
    toml = (f'format = "hierface-mcgurk-tuples"\nversion = 1\n[[example]]\naudio = "{w3}"\nvideo = "{w1}"\n'
            f'mcgurk = "x"\n[[tuple]]\naudio = "{w1}"\nvideo = "{w2}"\nmcgurk = "{w3}"\n')
    ts = parse_tuples(toml)
    out = tmp_path / "stim"
    m = build_stimuli(ts, out, model=trained, corpus=synthetic_corpus.root, sizes=[(48, 40), (96, 80)])
    assert len(m["stimuli"]) == 4 and len(m["examples"]) == 1
    assert {(e["type"], e["size"]) for e in m["stimuli"]} == {(t, s) for t in ("real", "synthetic")
                                                              for s in ("48x40", "96x80")}
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk["stimuli"] == m["stimuli"]
    decoded = {}
    for e in m["stimuli"]:
        path = out / e["file"]
        head = path.read_bytes()[:4096]
        assert head.find(b"moov") != -1 and (head.find(b"mdat") == -1 or head.find(b"moov") < head.find(b"mdat")), \
            "not faststart"
        with av.open(str(path)) as c:
            v, a = c.streams.video[0], c.streams.audio[0]
            assert v.codec_context.name == "h264" and v.codec_context.pix_fmt == "yuv420p"
            assert a.codec_context.name == "aac"
            assert (v.codec_context.width, v.codec_context.height) == (e["width"], e["height"])
            frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
        assert len(frames) == e["n_frames"]
        assert e["audio_word"]["word"] == w1 and e["video_word"]["word"] == w2
        decoded[(e["type"], e["size"])] = np.array(frames, np.float32)
    # the synthetic video differs from the real one (the model's mouth), mostly in the lower face
    real, syn = decoded[("real", "96x80")], decoded[("synthetic", "96x80")]
    d = np.abs(real - syn).mean(axis=(0, 3))
    assert d.mean() > 1.0
    # the audio word sits at the stimulus's word onset: find it by cross-correlation with the corpus
    e = m["stimuli"][0]
    from hierface.io.media import read_audio

    audio, sr = read_audio(out / e["file"])
    assert sr == synthetic_corpus.audio_sample_rate
    obs = synthetic_corpus.observation(e["audio_word"]["observation"])
    s0 = obs.sample_start + int(round(e["audio_word"]["word_start_s"] * sr))
    s1 = obs.sample_start + int(round(e["audio_word"]["word_end_s"] * sr))
    word = synthetic_corpus.audio[s0:s1]
    lag = int(np.argmax(np.correlate(audio, word, mode="valid")))
    assert abs(lag / sr - e["word_onset_s"]) < 0.005
    assert abs(len(audio) / sr - e["duration_s"]) < 0.05


def test_missing_word_is_a_clear_error(synthetic_corpus, tmp_path):
    cw = CorpusWords(synthetic_corpus.root)
    with pytest.raises(CorpusError, match="never said"):
        cw.occurrences("antidisestablishmentarianism")
    ts = parse_tuples('format = "hierface-mcgurk-tuples"\nversion = 1\n[[tuple]]\naudio = "zyzzyva"\n'
                      'video = "qoph"\nmcgurk = "x"\n')
    with pytest.raises(HierfaceError, match="zyzzyva"):
        build_stimuli(ts, tmp_path / "o", corpus=synthetic_corpus.root, real_only=True, sizes=[(32, 32)])
    with pytest.raises(HierfaceError, match="--model"):
        build_stimuli(ts, tmp_path / "o", corpus=synthetic_corpus.root, sizes=[(32, 32)])
