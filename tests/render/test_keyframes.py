"""Keyframe files: parsing, evaluation, behaviours, limits and error messages."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal

from hierface.errors import InputFileError, SpecError
from hierface.models.interpolate import upsample_tracks
from hierface.synthesis.keyframes import (
    THESIS_MODEL1_MODE_MAP,
    ModeMap,
    ModeRef,
    NodeModes,
    load_keyframes,
    params_to_sd,
    parse_keyframes,
    sd_to_params,
)

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "keyframes.toml"
NAMES = ["face", "lower_face", "mouth", "left_eyebrow", "left_eye", "right_eyebrow", "right_eye"]
NODES = {n: NodeModes(np.array([2.0, 1.0, 0.5])) for n in NAMES}
MAP = ModeMap(
    eye_close={"left": ModeRef("left_eye", 1, +1), "right": ModeRef("right_eye", 1, -1)},
    eye_widen={"left": ModeRef("left_eye", 0, +1), "right": ModeRef("right_eye", 0, -1)},
    brow_raise={"left": ModeRef("left_eyebrow", 0, +1), "right": ModeRef("right_eyebrow", 0, -1)},
    smile=ModeRef("lower_face", 1, +1),
)


def render(text, *, rate=25, n_frames=None, mode_map=MAP, nodes=NODES, source="kf.toml"):
    return parse_keyframes(text, source=source).render(rate=rate, n_frames=n_frames, mode_map=mode_map, nodes=nodes)


# ------------------------------------------------------------------ tracks

TRACK = """
[[track]]
node = "left_eyebrow"
mode = 0
keys = [
  { frame = 2, value = 0.0 },
  { frame = 6, value = 2.0 },
  { frame = 8, value = -1.0 },
]
"""


def test_track_linear_inbetween_and_holds():
    out = render(TRACK, n_frames=12)
    assert set(out) == set(NAMES)
    col = out["left_eyebrow"][:, 0]
    assert_allclose(col, [0, 0, 0, 0.5, 1.0, 1.5, 2.0, 0.5, -1, -1, -1, -1])
    # every other mode / node untouched
    assert_array_equal(out["left_eyebrow"][:, 1:], 0)
    assert_array_equal(out["right_eye"], 0)
    assert out["mouth"].shape == (12, 3)


def test_rate_50_is_the_25_fps_rendering_upsampled():
    a = render(TRACK, rate=25, n_frames=12)["left_eyebrow"]
    b = render(TRACK, rate=50, n_frames=24)["left_eyebrow"]
    assert_allclose(b, upsample_tracks(a, src_rate=25, dst_rate=50))


def test_frame_and_time_agree_and_fps_is_honoured():
    by_time = TRACK.replace("frame = 6", "time = 0.26")  # centre of frame 6 at 25 fps
    assert_allclose(render(by_time, n_frames=12)["left_eyebrow"], render(TRACK, n_frames=12)["left_eyebrow"])
    # the same file at fps = 50: frames are half as long
    at50 = "fps = 50\n" + TRACK
    s = parse_keyframes(at50, source="x.toml")
    assert s.tracks[0].keys[1].time_s == pytest.approx(6.5 / 50)
    out = s.render(rate=50, n_frames=12, mode_map=MAP, nodes=NODES)["left_eyebrow"][:, 0]
    assert_allclose(out, [0, 0, 0, 0.5, 1.0, 1.5, 2.0, 0.5, -1, -1, -1, -1])


@settings(max_examples=30, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(0, 60), st.floats(-2.5, 2.5)), min_size=1, max_size=6, unique_by=lambda kv: kv[0]
    )
)
def test_track_passes_through_keys_and_stays_in_their_range(keys):
    body = ",\n".join(f"{{ frame = {f}, value = {v!r} }}" for f, v in keys)
    text = f'[[track]]\nnode = "left_eye"\nmode = 2\nkeys = [\n{body}\n]\n'
    out = render(text, n_frames=70)["left_eye"][:, 2]
    for f, v in keys:
        assert out[f] == pytest.approx(v)
    vals = [v for _, v in keys]
    assert out.min() >= min(vals) - 1e-12 and out.max() <= max(vals) + 1e-12


def test_duration():
    s = parse_keyframes(TRACK, source="a.toml")
    assert s.duration_s == pytest.approx(9 / 25)  # last key-moment is frame 8, included
    assert s.n_frames(rate=25) == 9 and s.n_frames(rate=50) == 18
    s2 = parse_keyframes("duration = 100\n" + TRACK, source="a.toml")
    assert s2.duration_s == pytest.approx(4.0)
    assert parse_keyframes("duration_s = 2.5", source="a.toml").n_frames(rate=50) == 125
    assert parse_keyframes("", source="a.toml").duration_s == 0.0


# ------------------------------------------------------------------ behaviours


def test_blink_timing_at_25_and_50():
    text = '[[behaviour]]\ntype = "blink"\nframe = 4\nintensity = 3.0\n'
    out = render(text, n_frames=20)
    left, right = out["left_eye"][:, 1], out["right_eye"][:, 1]
    expect = np.zeros(20)
    expect[4:8] = [0, 1, 2, 3]
    expect[8:15] = 3 - 3 * np.arange(1, 8) / 7
    assert_allclose(left, expect, atol=1e-12)
    assert_allclose(right, -expect, atol=1e-12)  # the right eye closes with negative values here
    # at 50 Hz the onset lasts 6 frames and the offset 14: the same seconds
    fifty = render(text, rate=50, n_frames=40)["left_eye"][:, 1]
    # the blink spans 0.18 s (centre of frame 4) to 0.58 s (centre of frame 14): 9 video
    # frames and 20 50-Hz frames strictly inside
    assert np.count_nonzero(left) == 9 and np.count_nonzero(fifty) == 20
    assert fifty[14] == pytest.approx(3.0 * (0.29 - 0.18) / 0.12)  # on the 0.12 s onset ramp
    assert_allclose(fifty, upsample_tracks(left[:, None], src_rate=25, dst_rate=50)[:, 0], atol=1e-12)


def test_wink_only_one_eye_and_hold():
    text = '[[behaviour]]\ntype = "wink"\nside = "right"\nframe = 0\nintensity = 2.0\nhold = 5\n'
    out = render(text, n_frames=20)
    assert_array_equal(out["left_eye"], 0)
    r = out["right_eye"][:, 1]
    assert_allclose(r[3:9], -2.0)  # closed from frame 3 for the 5-frame hold (frames 3..8)
    assert r[9] > -2.0 and r[15] == 0.0


def test_brows_raise_lower_and_asymmetric():
    text = """
[[behaviour]]
type = "brow_raise"
frame = 0
intensity = 2.0
onset = 2
hold = 2
offset = 2
[[behaviour]]
type = "brow_lower"
side = "right"
frame = 10
intensity = 1.0
onset = 1
hold = 3
offset = 1
[[behaviour]]
type = "brow_raise"
side = "left"
frame = 10
intensity = 1.5
onset_s = 0.04
hold = 3
offset = 1
"""
    out = render(text, n_frames=20)
    l, r = out["left_eyebrow"][:, 0], out["right_eyebrow"][:, 0]
    assert_allclose(l[:7], [0, 1, 2, 2, 2, 1, 0])
    assert_allclose(r[:7], [0, -1, -2, -2, -2, -1, 0])  # right brow raises with negative values
    assert_allclose(l[11:15], 1.5)
    assert_allclose(r[11:15], 1.0)  # lowered: the opposite of its raise sign
    assert l[16] == 0 and r[16] == 0


def test_eyes_widen_narrow_and_smile():
    text = """
[[behaviour]]
type = "eyes_widen"
side = "left"
frame = 0
intensity = 1.0
onset = 1
hold = 1
offset = 1
[[behaviour]]
type = "eyes_narrow"
frame = 5
intensity = 1.0
onset = 1
hold = 1
offset = 1
[[behaviour]]
type = "smile"
frame = 0
intensity = 2.0
onset = 2
apex = 3
offset = 2
"""
    out = render(text, n_frames=10)
    assert_allclose(out["left_eye"][:, 0], [0, 1, 1, 0, 0, 0, -1, -1, 0, 0])
    assert_allclose(out["right_eye"][:, 0], [0, 0, 0, 0, 0, 0, 1, 1, 0, 0])
    assert_allclose(out["lower_face"][:, 1], [0, 1, 2, 2, 2, 2, 1, 0, 0, 0])


def test_behaviours_add_to_tracks():
    text = """
[[track]]
node = "left_eye"
mode = 1
keys = [{ frame = 0, value = 1.0 }]
[[behaviour]]
type = "blink"
frame = 0
intensity = 1.5
onset = 1
offset = 1
"""
    out = render(text, n_frames=4)["left_eye"][:, 1]
    assert_allclose(out, [1.0, 2.5, 1.0, 1.0])


# ------------------------------------------------------------------ limits


def test_default_limit_clips_with_warning(caplog):
    text = '[[track]]\nnode = "mouth"\nmode = 2\nkeys = [{ frame = 0, value = 0.0 }, { frame = 10, value = 5.0 }]\n'
    with caplog.at_level(logging.WARNING, logger="hierface.synthesis.keyframes"):
        out = render(text, n_frames=12)["mouth"][:, 2]
    assert out.max() == 3.0 and out[5] == pytest.approx(2.5)
    msg = " ".join(r.getMessage() for r in caplog.records)
    assert "'mouth' mode 2" in msg and "clipped" in msg
    # frame 6 reaches exactly 3.0 (not beyond); frames 7-11 (from 0.30 s) are clipped
    assert "0.300 s" in msg and "frames 7-11" in msg


def test_limit_override_in_file(caplog):
    text = """
default_limit = 4.0
[[behaviour]]
type = "blink"
frame = 0
intensity = 3.5
[limits.left_eye]
1 = [0.0, 2.0]
"""
    with caplog.at_level(logging.WARNING):
        out = render(text, n_frames=12)
    assert out["left_eye"][:, 1].max() == 2.0
    assert out["right_eye"][:, 1].min() == pytest.approx(-3.5)  # default_limit 4 leaves it
    assert any("left_eye" in r.getMessage() for r in caplog.records)
    assert not any("right_eye" in r.getMessage() for r in caplog.records)
    inline = parse_keyframes('[limits]\nright_eye = { 1 = [-3.0, 0.0] }\n', source="a.toml")
    assert inline.limits_for("right_eye", 3)[1][1] == 0.0


# ------------------------------------------------------------------ the example and JSON


def test_example_file_renders():
    s = load_keyframes(EXAMPLE)
    kinds = [(b.kind, b.side) for b in s.behaviours]
    assert ("blink", "both") in kinds and ("wink", "left") in kinds and ("wink", "right") in kinds
    assert any(b.kind == "blink" and b.hold_s > 0 for b in s.behaviours)  # both eyes held closed
    assert ("brow_raise", "both") in kinds and ("brow_lower", "both") in kinds
    assert ("brow_raise", "left") in kinds and ("brow_lower", "right") in kinds
    assert s.duration_s == pytest.approx(8.0)
    out = s.render(rate=50, mode_map=THESIS_MODEL1_MODE_MAP, nodes=NODES)
    assert out["left_eye"].shape == (400, 3)
    assert out["left_eye"][:, 1].max() > 2.5 and out["right_eye"][:, 1].min() < -2.5
    l, r = out["left_eyebrow"][:, 0], out["right_eyebrow"][:, 0]
    assert np.any((l > 1) & (r > 1))  # thesis signs: left raised (+) while right lowered (+)


def test_json_is_accepted(tmp_path):
    data = {"fps": 25, "track": [{"node": "left_eye", "mode": 0, "keys": [{"frame": 0, "value": 1.0}]}],
            "behaviour": [{"type": "wink", "side": "left", "frame": 2, "intensity": 1.0}]}
    p = tmp_path / "k.json"
    p.write_text(json.dumps(data, indent=2))
    out = load_keyframes(p).render(rate=25, n_frames=3, mode_map=MAP, nodes=NODES)
    assert_allclose(out["left_eye"][:, 0], 1.0)


def test_sd_to_params_and_back():
    tr = {"left_eye": np.array([[1.0, 2.0, -1.0]])}
    p = sd_to_params(tr, NODES | {"left_eye": [2.0, 1.0, 0.0]})
    assert_allclose(p["left_eye"], [[2.0, 2.0, 0.0]])
    assert_allclose(params_to_sd(p, {"left_eye": [2.0, 1.0, 0.0]})["left_eye"], [[1.0, 2.0, 0.0]])


def test_mode_map_round_trip():
    d = MAP.to_dict()
    assert ModeMap.from_dict(json.loads(json.dumps(d))) == MAP
    with pytest.raises(SpecError, match="unknown mode-map role"):
        ModeMap.from_dict({"eye_open": {}})


# ------------------------------------------------------------------ errors


def err(text, *, source="kf.toml", **kw):
    with pytest.raises(SpecError) as info:
        render(text, source=source, **kw)
    return str(info.value)


def test_error_unknown_node_names_line_and_choices():
    msg = err('\n\n[[track]]\nnode = "left_eyes"\nmode = 0\nkeys = [{ frame = 0, value = 1.0 }]\n')
    assert "kf.toml, line 4" in msg and "'left_eyes'" in msg and "did you mean 'left_eye'" in msg


def test_error_mode_index_too_large():
    msg = err('[[track]]\nnode = "left_eye"\nmode = 3\nkeys = [{ frame = 0, value = 1.0 }]\n')
    assert "line 3" in msg and "mode = 2" in msg


def test_error_negative_time_points_at_the_key():
    text = ('[[track]]\nnode = "left_eye"\nmode = 0\nkeys = [\n  { frame = 0, value = 1.0 },\n'
            '  { time = -0.5, value = 1.0 },\n]\n')
    msg = err(text)
    assert "line 6" in msg and "negative" in msg


def test_error_unknown_behaviour_suggests():
    msg = err('fps = 25\n\n[[behaviour]]\ntype = "blinks"\nframe = 1\nintensity = 2\n')
    assert "line 4" in msg and "did you mean 'blink'" in msg


def test_error_unknown_side():
    msg = err('[[behaviour]]\ntype = "wink"\nframe = 1\nintensity = 2\nside = "up"\n')
    assert "line 5" in msg and "'up'" in msg and 'side = "left"' in msg
    msg = err('[[behaviour]]\ntype = "wink"\nframe = 1\nintensity = 2\n')
    assert "needs a side" in msg and "line 1" in msg
    msg = err('[[behaviour]]\ntype = "blink"\nside = "left"\nframe = 1\nintensity = 2\n')
    assert "line 3" in msg and "wink" in msg


def test_error_missing_and_negative_intensity():
    msg = err('[[behaviour]]\ntype = "blink"\nframe = 1\n\n[[behaviour]]\ntype = "brow_raise"\nframe = 1\n', )
    assert "line 1" in msg and "no intensity" in msg and "intensity = 3.0" in msg
    msg = err('[[behaviour]]\ntype = "blink"\nframe = 1\nintensity = 1\n[[behaviour]]\ntype = "brow_raise"\n'
              'frame = 1\nintensity = -2\n')
    assert "line 8" in msg and "brow_lower" in msg


def test_error_both_frame_and_time_and_no_time():
    assert "both frame and time" in err('[[behaviour]]\ntype = "blink"\nframe = 1\ntime = 0.2\nintensity = 1\n')
    assert "no time" in err('[[behaviour]]\ntype = "blink"\nintensity = 1\n')


def test_error_duplicate_key_time_and_duplicate_track():
    msg = err('[[track]]\nnode = "left_eye"\nmode = 0\nkeys = [\n { frame = 3, value = 1 },\n { frame = 3, value = 2 },\n]\n')
    assert "same time" in msg and "line 6" in msg
    t = '[[track]]\nnode = "left_eye"\nmode = 0\nkeys = [{ frame = 3, value = 1 }]\n'
    msg = err(t + "\n" + t)
    assert "line 6" in msg and "second track" in msg and "line 1" in msg


def test_error_unknown_keys_and_sections():
    msg = err('[[track]]\nnode = "left_eye"\nmod = 0\nkeys = [{ frame = 3, value = 1 }]\n')
    assert "line 3" in msg and "did you mean 'mode'" in msg
    msg = err('fps = 25\n[[behavior]]\ntype = "blink"\n')
    assert "line 2" in msg and "did you mean 'behaviour'" in msg
    msg = err('[[behaviour]]\ntype = "smile"\nframe = 0\nintensity = 1\nhold = 3\n')
    assert "line 5" in msg and "apex" in msg


def test_error_behaviour_the_model_cannot_drive():
    msg = err('[[behaviour]]\ntype = "smile"\nframe = 0\nintensity = 1\n', mode_map=THESIS_MODEL1_MODE_MAP)
    assert "line 1" in msg and "smile" in msg and "mode map" in msg


def test_error_bad_limits():
    msg = err('[limits.left_eye]\n1 = [3.0, 0.0]\n')
    assert "line 2" in msg and "[0, 3]" in msg
    msg = err('\n[limits.left_eyez]\n1 = [0.0, 3.0]\n')
    assert "line 3" in msg and "left_eyez" in msg


def test_error_toml_syntax_has_line():
    msg = err('fps = 25\n[[track]]\nnode = left_eye\n')
    assert "kf.toml, line 3" in msg and "TOML" in msg


def test_error_json_syntax_and_semantics_have_lines(tmp_path):
    msg = err('{\n  "fps": 25,\n  "track": [\n}\n', source="k.json")
    assert "k.json, line 4" in msg and "JSON" in msg
    text = json.dumps({"behaviour": [{"type": "blink", "frame": 1, "intensity": 1},
                                     {"type": "wink", "side": "middle", "frame": 1, "intensity": 1}]}, indent=2)
    msg = err(text, source="k.json")
    want = 1 + text.splitlines().index('      "side": "middle",')
    assert f"line {want}" in msg


def test_error_lines_ignore_comments_and_follow_subtables():
    text = """[[behaviour]]
type = "wink"
# side = "left"   (a comment must not be taken for the key)
frame = 1
intensity = 1
side = "centre"
"""
    assert "line 6" in err(text)
    text = """[[track]]
node = "left_eye"
mode = 0
[[track.keys]]
frame = 0
value = 1.0
[[track.keys]]
frame = -2
value = 1.0
"""
    assert "line 8" in err(text)


def test_missing_file_is_input_error(tmp_path):
    with pytest.raises(InputFileError, match="not found"):
        load_keyframes(tmp_path / "nope.toml")
