from __future__ import annotations

import numpy as np
import pytest

from hierface.errors import SpecError
from hierface.hierarchy.spec import check_geometry, load_spec


def test_builtin_specs_load_with_the_thesis_structure():
    m1 = load_spec("model1")
    assert m1.root.name == "face"
    assert {n.name: n.parent for n in m1.nodes} == {
        "face": None, "lower_face": "face", "mouth": "lower_face", "right_eyebrow": "face",
        "right_eye": "right_eyebrow", "left_eyebrow": "face", "left_eye": "left_eyebrow"}
    assert m1.node("mouth").animation == "speech"
    assert m1.node("left_eye").animation == "keyframe" and m1.node("lower_face").animation == "driven"
    # the nose is in the lower face so it stays anchored when the mouth opens (4.6.1)
    assert {30, 31, 33, 35} <= set(m1.node("lower_face").landmarks)
    assert m1.node("right_eyebrow").anchors and set(m1.node("right_eye").landmarks) <= set(m1.node("right_eyebrow").landmarks)
    # merge order: eyebrows before eyes, lower face before mouth
    order = [n.name for n in m1.top_down()]
    assert order.index("right_eyebrow") < order.index("right_eye") and order.index("lower_face") < order.index("mouth")
    m2 = load_spec("model2")
    assert [n.name for n in m2.nodes] == ["face", "mouth"]
    assert len(m2.node("mouth").landmarks) > len(m1.node("mouth").landmarks)


def test_padding_points_are_affine_combinations():
    spec = load_spec("model1")
    mouth = spec.node("mouth")
    lm = np.random.default_rng(0).normal(size=(68, 2)) * 20 + 100
    pts = mouth.points(lm)
    assert pts.shape == (mouth.n_points, 2)
    np.testing.assert_allclose(pts[: len(mouth.landmarks)], lm[list(mouth.landmarks)])
    pad = mouth.padding[0]
    np.testing.assert_allclose(pts[len(mouth.landmarks)], sum(w * lm[i] for i, w in zip(pad.indices, pad.weights)))
    # translation moves padding points with the face; batches work
    np.testing.assert_allclose(mouth.points(lm + 5.0), pts + 5.0)
    assert mouth.points(np.stack([lm, lm]))[1].shape == pts.shape


def test_geometry_on_real_mean_face(grid_clips):
    from hierface.landmarks.dlib68 import DlibLandmarker
    from hierface.io import media

    lm = DlibLandmarker()
    pts = lm.detect(media.read_frame(grid_clips[0], 10)).points
    for name in ("model1", "model2"):
        check_geometry(load_spec(name), pts)


def write(tmp_path, text):
    p = tmp_path / "spec.toml"
    p.write_text(text)
    return p


BASE = """
[hierarchy]
name = "t"
[[node]]
name = "face"
landmarks = ["0-67"]
"""


@pytest.mark.parametrize("extra,match", [
    ('[[node]]\nname = "m"\nparent = "face"\nlandmarks = [48, 70, 50]\n', "unknown landmark 70"),
    ('[[node]]\nname = "m"\nparent = "nose"\nlandmarks = ["48-67"]\n', "unknown parent 'nose'"),
    ('[[node]]\nname = "m"\nparent = "face"\nlandmarks = [48, 49]\n', "at least 3 are needed"),
    ('[[node]]\nname = "m"\nparent = "face"\nlandmarks = ["48-67"]\nanimation = "dance"\n', "animation 'dance'"),
    ('[[node]]\nname = "m"\nparent = "face"\nlandmarks = ["48-67"]\nanchors = [1]\n', "anchor"),
    ('[[node]]\nname = "m"\nparent = "face"\nlandmarks = ["48-67"]\npadding = [{ from = [[48, 1.0], [50, 0.5]] }]\n',
     "sum to 1"),
    ('[[node]]\nname = "m"\nparent = "face"\nlandmarks = ["48-67"]\ncolour = 1\n', "unknown key"),
    ('[[node]]\nname = "face"\nparent = "face"\nlandmarks = ["48-67"]\n', "used twice"),
])
def test_bad_specs_say_what_is_wrong(tmp_path, extra, match):
    with pytest.raises(SpecError, match=match):
        load_spec(write(tmp_path, BASE + extra))


def test_cycles_and_children_outside_parents(tmp_path):
    cyc = BASE + ('[[node]]\nname = "a"\nparent = "b"\nlandmarks = ["48-67"]\n'
                  '[[node]]\nname = "b"\nparent = "a"\nlandmarks = ["48-67"]\n')
    with pytest.raises(SpecError, match="cycle"):
        load_spec(write(tmp_path, cyc))
    outside = BASE + ('[[node]]\nname = "mouth"\nparent = "face"\nlandmarks = ["48-67"]\n'
                      '[[node]]\nname = "eye"\nparent = "mouth"\nlandmarks = ["36-41"]\n')
    with pytest.raises(SpecError, match="outside its parent 'mouth'"):
        load_spec(write(tmp_path, outside))
    pad_out = BASE + ('[[node]]\nname = "mouth"\nparent = "face"\nlandmarks = ["48-67"]\n'
                      'padding = [{ name = "far", from = [[48, 4.0], [54, -3.0]] }]\n')
    spec = load_spec(write(tmp_path, pad_out))
    face = np.zeros((68, 2))
    face[:17] = np.stack([np.linspace(0, 100, 17), 50 + 50 * np.sin(np.linspace(0, np.pi, 17))], 1)
    face[17:] = np.random.default_rng(1).uniform([20, 10], [80, 90], size=(51, 2))
    face[48], face[54] = [40, 70], [60, 70]
    with pytest.raises(SpecError, match="reaches outside its parent 'face' at point"):
        check_geometry(spec, face)


def test_missing_and_invalid_files(tmp_path):
    with pytest.raises(SpecError, match="no such hierarchy"):
        load_spec(tmp_path / "nope.toml")
    with pytest.raises(SpecError, match="not valid TOML"):
        load_spec(write(tmp_path, "[[node]\nname="))
    with pytest.raises(SpecError, match="no \\[\\[node\\]\\]"):
        load_spec(write(tmp_path, "[hierarchy]\nname='x'\n"))
