"""The demo (what `make demo` runs) end to end on a tiny synthetic speaker."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from hierface.cli import main
from hierface.demo import run_demo
from hierface.io import media
from tests.media_helpers import ffmpeg, join_clips, write_clip


def test_demo_runs_every_stage(tmp_path):
    report = run_demo(tmp_path / "demo", minutes=0.5, seed=1, progress=False)
    text = report.read_text()
    for heading in ("## 1. Acquire", "## 2. Learn", "## 3. Animate", "## 4. Evaluate"):
        assert heading in text
    out = tmp_path / "demo"
    for f in ("out.mp4", "strip.png", "strip_blink.png", "strip_real.png", "landmarks.png", "evaluation/metrics.json",
              "evaluation/trajectories.png"):
        assert (out / f).exists(), f
    metrics = json.loads((out / "metrics.json").read_text())
    ev = metrics["evaluation"]
    for method in ("select", "regress"):  # the default and the regressor follow the held-out speech
        assert ev[method]["mouth_open_corr"]["mean"] > ev["mismatched_audio"]["mouth_open_corr"]["mean"], method
    assert "held_out_vs_truth_mouth_open_corr" in ev
    assert "## What went wrong" in text
    manifest = json.loads((out / "model" / "manifest.json").read_text())
    assert manifest["stages"]["speech"]["speech_frontend"] == "vtln"


def test_demo_retrains_a_speech_stage_from_before_the_default_front_end():
    """A demo folder made before vtln became the default (a cmn stage, or one without the setting) gets
    its speech stage trained again; a stage of today's default is kept."""
    from hierface.demo import speech_stage_current

    assert speech_stage_current({"stages": {"speech": {"speech_frontend": "vtln"}}})
    assert not speech_stage_current({"stages": {"speech": {"speech_frontend": "cmn"}}})
    assert not speech_stage_current({"stages": {"speech": {"methods": ["regress"]}}})
    assert not speech_stage_current({"stages": {}}) and not speech_stage_current({})


@pytest.fixture(scope="module")
def bad_recordings(shared_data, tmp_path_factory) -> dict[str, Path]:
    """Inputs that cannot make a demo: a 5-s clip, a face 40 px wide, no audio."""
    d = tmp_path_factory.mktemp("bad")
    dev = sorted((shared_data / "grid_s1" / "dev").glob("*.mpg"))
    two = join_clips(dev[:2], d / "six.mp4")
    short = d / "five_s.mp4"
    ffmpeg("-i", str(two), "-t", "5", "-c", "copy", str(short))
    small = d / "face40.mp4"
    ffmpeg("-i", str(join_clips(dev, d / "sixty.mp4")), "-vf", "scale=144:116,pad=360:288:108:86",
           "-c:v", "libx264", "-c:a", "aac", str(small))
    mute = write_clip(d / "mute.mp4", list(media.iter_frames(dev[0])) * 3)
    return {"short": short, "small face": small, "no audio": mute}


@pytest.mark.parametrize("case, words", [("short", "s of speech"), ("small face", "px wide"),
                                         ("no audio", "no audio stream")])
def test_demo_refuses_footage_that_cannot_work_within_10_s(bad_recordings, case, words, tmp_path, capsys):
    t = time.perf_counter()
    assert main(["-q", "demo", "--out", str(tmp_path / "d"), "--video", str(bad_recordings[case])]) != 0
    assert time.perf_counter() - t < 10
    err = capsys.readouterr().err
    assert err.count("hierface: error:") == 1 and words in err and "Traceback" not in err
    assert "What went wrong" in (tmp_path / "d" / "report.md").read_text()
    assert not (tmp_path / "d" / "corpus").exists()
