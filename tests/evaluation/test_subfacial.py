"""Blink detection on hand-made trajectories, trajectory plots and the ``hierface analyse`` command."""

from __future__ import annotations

import argparse
import json
import shutil

import numpy as np
import pytest

from hierface.errors import CorpusError, HierfaceError, SpecError
from hierface.evaluation.subfacial import (
    Blink,
    BlinkRule,
    analyse_blinks,
    blink_table,
    detect_blinks,
    finite_segments,
    pair_blinks,
    plot_blinks,
    plot_trajectory,
    summarise_blinks,
)
from hierface.hierarchy.model import HierarchicalModel

from tests.hierarchy.test_build import corpus_dir, model1_dir  # noqa: F401  (session fixtures)

FPS = 25.0


def blink_shape(onset: int, apex: int, offset: int, depth: float) -> np.ndarray:
    """Frames strictly between the last open frame and the first reopened one.

    ``onset - 1`` closing frames, ``apex`` frames at ``-depth``, ``offset - 1`` reopening frames; the
    in-between frames lie between 25 % and 70 % of the depth, clear of both the open level (within
    15 %) and the apex (within 20 %).
    """
    close = -depth * np.linspace(0.25, 0.7, onset - 1)
    hold = np.full(apex, -depth)
    reopen = -depth * np.linspace(0.7, 0.25, offset - 1)
    return np.concatenate([close, hold, reopen])


def make_track(n: int, blinks: list[tuple[int, int, int, int, float]], *, level: float = 0.5) -> np.ndarray:
    """An open level with blinks (start = last open frame, onset, apex, offset, depth)."""
    x = np.full(n, level)
    for s, on, ap, off, depth in blinks:
        shape = blink_shape(on, ap, off, depth)
        x[s + 1:s + 1 + shape.size] += shape
    return x


# ------------------------------------------------------------------ detection on hand-made tracks


def test_known_blinks_have_exact_durations_and_magnitudes():
    truth = [(20, 3, 1, 7, 3.0), (60, 2, 3, 5, 4.0), (100, 4, 2, 8, 2.5)]
    x = make_track(150, truth)
    found = detect_blinks(x, fps=FPS, eye="left")
    assert len(found) == 3
    for b, (s, on, ap, off, depth) in zip(found, truth):
        assert (b.start, b.onset, b.apex, b.offset) == (s, on, ap, off)
        assert b.end == s + on + ap + off - 1 and b.duration == b.end - b.start
        assert b.magnitude == pytest.approx(depth) and b.open_level == pytest.approx(0.5)
        assert b.apex_value == pytest.approx(0.5 - depth)
        assert b.complete and b.kind == "blink" and b.eye == "left"
    # the thesis's blink: open at frame 4, peak at 7, reopened by 14 -> onset 3, apex 1, offset 7
    thesis = detect_blinks(make_track(40, [(4, 3, 1, 7, 3.9)]), fps=FPS)[0]
    assert (thesis.start, thesis.apex_start, thesis.end) == (4, 7, 14)


def test_shallow_dips_slow_drifts_and_noise_are_not_blinks():
    rng = np.random.default_rng(0)
    t = np.arange(500)
    x = 0.2 * rng.standard_normal(500)           # open-eye jitter
    x += make_track(500, [(100, 2, 1, 3, 1.2)], level=0.0)  # a 1.2 s.d. dip: below threshold
    x -= 3.0 * t / 500                           # the eye narrowing slowly by 3 s.d. over 20 s
    assert detect_blinks(x, fps=FPS) == []
    x += make_track(500, [(300, 3, 2, 6, 3.5)], level=0.0)
    found = detect_blinks(x, fps=FPS)
    assert len(found) == 1 and 300 <= found[0].deepest <= 306
    # a higher threshold loses it, a lower one finds the small dip too
    assert detect_blinks(x, fps=FPS, rule=BlinkRule(threshold_sd=5.0)) == []
    assert len(detect_blinks(x, fps=FPS, rule=BlinkRule(threshold_sd=1.0))) == 2


def test_double_dip_without_reopening_is_one_event_and_long_closures_are_flagged():
    x = make_track(200, [(20, 2, 1, 3, 3.0)])
    x[23:26] = 0.5 - 2.5     # the eye stays shut-ish between two dips
    x[26:28] = 0.5 - 3.2
    ev = detect_blinks(x, fps=FPS)
    assert len(ev) == 1 and ev[0].deepest in (26, 27)
    y = make_track(200, [(50, 3, 30, 6, 3.0)])  # held shut for 1.2 s
    ev = detect_blinks(y, fps=FPS)
    assert len(ev) == 1 and ev[0].kind == "closure" and ev[0].apex == 30


def test_segments_and_nan_gaps_split_the_track():
    x = make_track(150, [(20, 3, 1, 7, 3.0), (70, 3, 1, 7, 3.0)])
    # an observation boundary in the middle of the second blink's offset
    ev = detect_blinks(x, fps=FPS, segments=[(0, 75), (75, 150)], names=["a", "b"])
    # the cut blink is two incomplete events, one on each side; only the whole one counts in the medians
    assert [b.observation for b in ev] == ["a", "a", "b"]
    assert [b.complete for b in ev] == [True, False, False]
    assert ev[2].start == 75
    s = summarise_blinks(ev, n_frames=150, fps=FPS)
    assert s["count"] == 3 and s["complete"] == 1 and s["median_offset"] == 7
    x[40:50] = np.nan
    assert finite_segments(x) == [(0, 40), (50, 150)]
    assert finite_segments(x, [(0, 30), (30, 150)]) == [(0, 30), (30, 40), (50, 150)]
    assert len(detect_blinks(x, fps=FPS)) == 2


def test_pairing_and_summary_numbers():
    def b(deepest, eye, onset=2):
        return Blink(start=deepest - onset, apex_start=deepest, apex_stop=deepest, end=deepest + 5, magnitude=3.0,
                     open_level=0.0, apex_value=-3.0, deepest=deepest, eye=eye)

    left = [b(10, "left"), b(50, "left"), b(200, "left")]
    right = [b(12, "right"), b(100, "right"), b(199, "right", onset=4)]
    pairs = pair_blinks(left, right, pair_frames=3)
    assert [(p[0] and p[0].deepest, p[1] and p[1].deepest) for p in pairs] == \
        [(10, 12), (50, None), (None, 100), (200, 199)]
    s = summarise_blinks(right, n_frames=1500, fps=FPS)  # 1 minute
    assert s["count"] == 3 and s["per_minute"] == pytest.approx(3.0)
    assert s["median_onset"] == 2 and s["median_apex"] == 1 and s["median_offset"] == 5
    assert s["median_duration"] == 7 and s["median_duration_s"] == pytest.approx(0.28)


def test_rule_checks():
    with pytest.raises(SpecError, match="threshold"):
        detect_blinks(np.zeros(10), fps=FPS, rule=BlinkRule(threshold_sd=0))
    with pytest.raises(SpecError, match="reopen_frac"):
        BlinkRule(reopen_frac=0.9, apex_frac=0.2).check()
    with pytest.raises(ValueError, match="fps"):
        detect_blinks(np.zeros(10), fps=0)


# ------------------------------------------------------------------ a small real model (3 GRID clips)


def test_real_model_blinks_and_plots(model1_dir, tmp_path):  # noqa: F811
    d = tmp_path / "model"
    shutil.copytree(model1_dir, d)
    m = HierarchicalModel.load(d)
    res = analyse_blinks(m)
    assert not (d / "semantics.json").exists()  # discovered and cached outside the model directory
    assert set(res.tracks) == {"left", "right"} and res.fps == 25.0
    for eye in ("left", "right"):
        info = res.modes[eye]
        c = np.asarray(m.params(info["node"])["c"][:, info["mode"]], dtype=np.float64)  # stored as float32
        np.testing.assert_allclose(res.tracks[eye], info["sign"] * c / info["sd"], equal_nan=True)
        assert np.isnan(res.tracks[eye][~m.used]).all()
        for bl in res.blinks[eye]:
            assert bl.magnitude > 1.5 and bl.observation in {o[0] for o in res.observations}
            obs = next(o for o in res.observations if o[0] == bl.observation)
            assert obs[1] <= bl.start <= bl.end < obs[2]
    assert res.summary["left"]["minutes"] == pytest.approx(m.used.sum() / 25 / 60, abs=1e-3)
    assert "both eyes" in blink_table(res)
    json.dumps(res.to_dict())
    start, stop = plot_blinks(res, tmp_path / "b.png", width=60)
    assert (tmp_path / "b.png").stat().st_size > 10_000 and stop - start == 60
    obs = res.observations[0]
    y = plot_trajectory(m, obs[0], "right_eye", 1, tmp_path / "t.png")
    sd = m.node_model("right_eye").appearance.std_[1]
    np.testing.assert_allclose(y, m.params("right_eye")["c"][obs[1]:obs[2], 1] / sd)
    assert (tmp_path / "t.png").stat().st_size > 10_000
    with pytest.raises(SpecError, match="appearance modes"):
        plot_trajectory(m, obs[0], "right_eye", 999, tmp_path / "x.png")
    with pytest.raises(SpecError, match="no node"):
        plot_trajectory(m, obs[0], "nose", 0, tmp_path / "x.png")
    with pytest.raises(CorpusError, match="no observation"):
        plot_trajectory(m, "zzzz", "right_eye", 0, tmp_path / "x.png")


def _cli(argv: list[str]) -> int:
    from hierface.commands import analyse_cmd

    parser = argparse.ArgumentParser(prog="hierface")
    analyse_cmd.register(parser.add_subparsers())
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_modes_blinks_trajectory(model1_dir, corpus_dir, tmp_path, capsys):  # noqa: F811
    d = tmp_path / "model"
    shutil.copytree(model1_dir, d)
    assert _cli(["analyse", "modes", str(d)]) == 0
    out = capsys.readouterr().out
    assert "eye_open.left" in out and "keyframe eye_close" in out and (d / "semantics.json").exists()
    assert _cli(["analyse", "blinks", str(d), "--out", str(tmp_path / "an"), "--node", "right_eye"]) == 0
    out = capsys.readouterr().out
    assert "right eye (right_eye mode" in out and "left eye" not in out
    data = json.loads((tmp_path / "an" / "blinks.json").read_text())
    assert set(data["blinks"]) == {"right"} and data["plot"]["file"] == "blinks.png"
    assert (tmp_path / "an" / "blinks.png").exists()
    assert _cli(["analyse", "blinks", str(d), "--json", "--width", "50"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert set(printed["summary"]) == {"left", "right", "both"} and (d / "analysis" / "blinks.png").exists()
    obs = json.loads((corpus_dir / "observations.json").read_text())["observations"][1]["name"]
    assert _cli(["analyse", "trajectory", str(d), "--observation", obs, "--node", "left_eyebrow", "--mode", "0",
                 "--out", str(tmp_path / "t.png")]) == 0
    assert obs in capsys.readouterr().out and (tmp_path / "t.png").exists()
    # user errors are HierfaceErrors with a way out
    with pytest.raises(SpecError, match="--width"):
        _cli(["analyse", "blinks", str(d), "--width", "3"])
    with pytest.raises(SpecError, match="threshold"):
        _cli(["analyse", "blinks", str(d), "--threshold", "-1"])
    with pytest.raises(HierfaceError, match="no such model directory"):
        _cli(["analyse", "modes", str(tmp_path / "nothing")])
    manifest = json.loads((d / "manifest.json").read_text())
    manifest["corpus"]["path"] = str(tmp_path / "moved")
    (d / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CorpusError, match="--corpus"):
        _cli(["analyse", "modes", str(d), "--refresh"])
    assert _cli(["analyse", "modes", str(d), "--refresh", "--corpus", str(corpus_dir)]) == 0
