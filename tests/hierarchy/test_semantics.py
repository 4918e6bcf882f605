"""Which mode does what: landmark measures, mode discovery on synthetic tracks, a real small model."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from hierface.errors import CorpusError, ModelFileError
from hierface.hierarchy.model import HierarchicalModel
from hierface.hierarchy.semantics import (
    SEMANTICS_FILE,
    ModeRole,
    ModeSemantics,
    brow_height,
    describe_modes,
    discover_modes,
    ensure_semantics,
    mode_map_for,
    eye_aperture,
    find_semantics,
    inner_lip_opening,
    interocular_distance,
    load_semantics,
    model_corpus,
    mouth_corner_spread,
    pearson_r,
    role_controls,
    role_measures,
    role_nodes,
)
from hierface.hierarchy.spec import load_spec

from .test_build import corpus_dir, model1_dir  # noqa: F401  (session fixtures)


def face(n: int, *, aperture=0.3, brow=0.4, lips=0.0, spread=0.8, angle=0.0) -> np.ndarray:
    """(n, 68, 2) toy faces: eye centres 100 px apart, eye width 30 px, given aperture / brow height / lips.

    ``aperture`` is lid distance / eye width, ``brow`` brow height above the eye corners / inter-ocular
    distance, ``lips`` inner-lip gap / inter-ocular, ``spread`` mouth-corner distance / inter-ocular.
    Each may be an (n,) array. ``angle`` rolls the whole face (radians).
    """
    ap, br, lp, sp = (np.broadcast_to(np.asarray(v, dtype=float), (n,)) for v in (aperture, brow, lips, spread))
    lm = np.zeros((n, 68, 2))
    lm[:] = np.stack([np.linspace(-80, 80, 68), np.full(68, 60.0)], -1)  # filler below the eyes
    for cx, (a, b, u1, u2, l1, l2) in ((-50.0, (36, 39, 37, 38, 41, 40)), (50.0, (45, 42, 44, 43, 46, 47))):
        # corners at cx -+ 15 (image x); upper lid at -ap*30/2, lower at +ap*30/2 (image y down)
        lm[:, a] = [cx - 15, 0]
        lm[:, b] = [cx + 15, 0]
        for u, l, x in ((u1, l1, cx - 5), (u2, l2, cx + 5)):
            lm[:, u, 0] = x
            lm[:, u, 1] = -ap * 15
            lm[:, l, 0] = x
            lm[:, l, 1] = ap * 15
    for i, x in zip(range(17, 22), np.linspace(-65, -35, 5)):
        lm[:, i] = np.stack([np.full(n, x), -br * 100], -1)
    for i, x in zip(range(22, 27), np.linspace(35, 65, 5)):
        lm[:, i] = np.stack([np.full(n, x), -br * 100], -1)
    lm[:, 48] = np.stack([-sp * 50, np.full(n, 80.0)], -1)
    lm[:, 54] = np.stack([sp * 50, np.full(n, 80.0)], -1)
    for top, bot, x in ((61, 67, -10), (62, 66, 0), (63, 65, 10)):
        lm[:, top] = np.stack([np.full(n, x), 80 - lp * 50], -1)
        lm[:, bot] = np.stack([np.full(n, x), 80 + lp * 50], -1)
    R = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    return lm @ R.T + np.array([180.0, 140.0])


# ------------------------------------------------------------------ measures on hand-made faces


def test_measures_on_a_hand_made_face_and_roll_invariance():
    for angle in (0.0, 0.4):
        lm = face(3, aperture=[0.3, 0.1, 0.0], brow=[0.4, 0.5, 0.3], lips=[0.0, 0.1, 0.2], spread=[0.8, 0.9, 1.0],
                  angle=angle)
        np.testing.assert_allclose(interocular_distance(lm), 100.0, atol=1e-9)
        for side in ("left", "right"):
            np.testing.assert_allclose(eye_aperture(lm, side), [0.3, 0.1, 0.0], atol=1e-9)
            np.testing.assert_allclose(brow_height(lm, side), [0.4, 0.5, 0.3], atol=1e-9)
        np.testing.assert_allclose(inner_lip_opening(lm), [0.0, 0.1, 0.2], atol=1e-9)
        np.testing.assert_allclose(mouth_corner_spread(lm), [0.8, 0.9, 1.0], atol=1e-9)


def test_sides_are_the_speakers_own():
    lm = face(1)
    lm[:, 37, 1] -= 6  # raise the upper lid of iBUG 36-41 = the speaker's right eye
    assert eye_aperture(lm, "right")[0] > eye_aperture(lm, "left")[0]
    with pytest.raises(ValueError, match="left' or 'right"):
        eye_aperture(lm, "image_left")


def test_role_nodes_follow_the_landmarks_of_the_spec():
    nodes = role_nodes(load_spec("model1"))
    assert nodes[("eye_open", "right")] == "right_eye" and nodes[("eye_open", "left")] == "left_eye"
    assert nodes[("brow_raise", "right")] == "right_eyebrow" and nodes[("brow_raise", "left")] == "left_eyebrow"
    assert nodes[("mouth_open", None)] == "mouth" and nodes[("smile", None)] == "lower_face"
    m2 = role_nodes(load_spec("model2"))
    assert ("eye_open", "left") not in m2 and m2[("mouth_open", None)] == "mouth"


# ------------------------------------------------------------------ discovery on synthetic tracks


def test_pearson_and_partial_correlation():
    rng = np.random.default_rng(0)
    z = rng.standard_normal(500)
    x = z + 0.1 * rng.standard_normal(500)
    y = z + 0.1 * rng.standard_normal(500)
    assert pearson_r(x, y) > 0.95
    assert abs(pearson_r(x, y, z)) < 0.2  # only z links them
    x[3] = np.nan
    assert math.isfinite(pearson_r(x, y))
    assert math.isnan(pearson_r(np.ones(10), y[:10]))


def _synthetic(F=400, seed=3):
    rng = np.random.default_rng(seed)
    t = np.arange(F)
    ap = 0.3 - 0.28 * (np.sin(t / 7.0) > 0.9) + 0.01 * rng.standard_normal(F)  # blinks
    br = 0.4 + 0.05 * np.sin(t / 40.0)                                            # slow brow raises
    lips = np.clip(0.1 * np.sin(t / 3.0), 0, None)
    lm = face(F, aperture=ap, brow=br, lips=lips)
    c = {}
    for node in ("left_eye", "right_eye", "left_eyebrow", "right_eyebrow", "mouth", "lower_face"):
        c[node] = rng.standard_normal((F, 5))
    c["right_eye"][:, 2] = -40.0 * (ap - ap.mean())            # mode 2 closes the right eye as it grows
    c["left_eye"][:, 0] = 40.0 * (ap - ap.mean())              # mode 0 opens the left eye
    c["left_eyebrow"][:, 1] = 200.0 * (br - br.mean())         # mode 1 raises the left brow
    c["right_eyebrow"][:, 3] = -200.0 * (br - br.mean())
    c["mouth"][:, 0] = 100 * lips
    c["left_eye"][:50] = np.nan                                # frames not used
    sds = {k: np.nanstd(v, axis=0) for k, v in c.items()}
    return lm, c, sds


def test_discovery_finds_the_right_mode_and_sign():
    lm, c, sds = _synthetic()
    roles = discover_modes(c, sds, role_measures(lm), role_nodes(load_spec("model1")))
    r = roles["eye_open.right"]
    assert (r.node, r.mode, r.sign) == ("right_eye", 2, -1.0) and r.r < -0.99
    r = roles["eye_open.left"]
    assert (r.node, r.mode, r.sign) == ("left_eye", 0, 1.0) and r.r > 0.99 and r.n_frames == 350
    assert r.sd == pytest.approx(sds["left_eye"][0])
    assert (roles["brow_raise.left"].mode, roles["brow_raise.left"].sign) == (1, 1.0)
    assert (roles["brow_raise.right"].mode, roles["brow_raise.right"].sign) == (3, -1.0)
    assert roles["brow_raise.right"].r < -0.99
    assert roles["mouth_open"].mode == 0 and roles["mouth_open"].r > 0.99
    # eye_widen never reuses the eye_open mode
    assert roles["eye_widen.right"].mode != 2 and math.isnan(roles["eye_widen.right"].candidate_r[2])
    assert not roles["eye_widen.right"].reliable  # only noise is left in that node
    # only the first n_candidates modes are searched
    roles3 = discover_modes(c, sds, role_measures(lm), role_nodes(load_spec("model1")), n_candidates=3)
    assert roles3["brow_raise.right"].mode != 3 and len(roles3["brow_raise.right"].candidate_r) == 3


def test_partial_correlation_keeps_blinks_out_of_the_brow_role():
    """Brow-above-corners that also rises in blinks (as with real landmarks) must not pick the blink mode."""
    F = 600
    rng = np.random.default_rng(5)
    ap = 0.3 - 0.25 * (rng.random(F) < 0.15)
    true_brow = 0.4 + 0.01 * rng.standard_normal(F)
    measured = true_brow - 0.3 * (ap - 0.3)  # the corners drop when the lids close
    lm = face(F, aperture=ap, brow=measured)
    c = {"left_eyebrow": rng.standard_normal((F, 4)) * 0.1}
    c["left_eyebrow"][:, 0] = 30 * (ap - ap.mean())           # the eye blinking inside the brow region
    c["left_eyebrow"][:, 1] = 100 * (true_brow - 0.4)          # the real brow movement
    sds = {"left_eyebrow": c["left_eyebrow"].std(axis=0)}
    nodes = {("brow_raise", "left"): "left_eyebrow"}
    plain = discover_modes(c, sds, role_measures(lm), nodes)
    assert plain["brow_raise.left"].mode == 0  # fooled by the blinks
    part = discover_modes(c, sds, role_measures(lm), nodes, controls=role_controls(lm))
    assert part["brow_raise.left"].mode == 1 and part["brow_raise.left"].r > 0.9
    assert math.isnan(part["brow_raise.left"].candidate_r[0])  # the blink mode is not even a candidate


def test_semantics_round_trip_mode_map_and_files(tmp_path):
    lm, c, sds = _synthetic()
    roles = discover_modes(c, sds, role_measures(lm), role_nodes(load_spec("model1")))
    sem = ModeSemantics(roles=roles, model_created="2026-01-01T00:00:00+00:00", corpus="/x")
    back = ModeSemantics.from_dict(json.loads(json.dumps(sem.to_dict())))
    assert back.roles.keys() == sem.roles.keys()
    for k in roles:
        a, b = roles[k], back.roles[k]
        assert (a.node, a.mode, a.sign, a.reliable) == (b.node, b.mode, b.sign, b.reliable)
        assert a.r == pytest.approx(b.r, abs=1e-6)
    mm = sem.mode_map()
    # eye_close is the negative of eye_open
    assert mm.eye_close["right"].mode == 2 and mm.eye_close["right"].sign == +1.0
    assert mm.eye_close["left"].mode == 0 and mm.eye_close["left"].sign == -1.0
    assert mm.brow_raise["right"].sign == -1.0
    assert "right" not in mm.eye_widen  # weak roles are left out of the keyframe map ...
    assert "right" in sem.mode_map(include_weak=True).eye_widen  # ... unless asked for
    assert mm.smile is None or mm.smile.node == "lower_face"
    path = sem.save(tmp_path)
    assert path.name == SEMANTICS_FILE
    assert load_semantics(tmp_path).roles["eye_open.right"].mode == 2


def test_errors_say_what_to_do(tmp_path):
    with pytest.raises(ModelFileError, match="hierface analyse modes"):
        load_semantics(tmp_path)
    (tmp_path / SEMANTICS_FILE).write_text("{not json")
    with pytest.raises(ModelFileError, match="--refresh"):
        load_semantics(tmp_path)
    (tmp_path / SEMANTICS_FILE).write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ModelFileError, match="not a hierface semantics file"):
        load_semantics(tmp_path)
    fake = SimpleNamespace(manifest={"corpus": {"path": str(tmp_path / "gone")}}, n_frames=10)
    with pytest.raises(CorpusError, match="no longer exists.*--corpus"):
        model_corpus(fake)
    with pytest.raises(CorpusError, match="does not say"):
        model_corpus(SimpleNamespace(manifest={}, n_frames=10))


# ------------------------------------------------------------------ a small real model (3 GRID clips)


def test_real_model_semantics(model1_dir, corpus_dir, tmp_path):  # noqa: F811
    m = HierarchicalModel.load(model1_dir)
    sem = find_semantics(m)
    for side in ("left", "right"):
        r = sem.get("eye_open", side)
        assert r.node == f"{side}_eye" and 0 <= r.mode < 4 and r.sign in (1.0, -1.0)
        assert abs(r.r) > 0.8 and r.reliable  # blinks dominate the eye nodes (r -0.98 / -0.99 on these clips)
        assert math.isfinite(r.r) and abs(r.r) == pytest.approx(max(abs(v) for v in r.candidate_r if math.isfinite(v)))
        assert r.sd == pytest.approx(float(m.node_model(r.node).appearance.std_[r.mode]))
        b = sem.get("brow_raise", side)
        assert b.node == f"{side}_eyebrow" and math.isfinite(b.r)
        assert r.n_frames == int(m.used.sum())
    text = describe_modes(m, semantics=sem)
    for word in ("left_eye", "right_eyebrow", "eye_open.left", "s.d.", "keyframe eye_close"):
        assert word in text
    # a corpus that moved: the recorded path is gone, an explicit one works
    moved = dict(m.manifest)
    moved["corpus"] = dict(m.manifest["corpus"], path=str(tmp_path / "moved"))
    m.manifest = moved
    with pytest.raises(CorpusError, match="no longer exists"):
        find_semantics(m)
    assert find_semantics(m, corpus=corpus_dir).get("eye_open", "left").mode == sem.get("eye_open", "left").mode


def test_ensure_semantics_caches_reuses_and_refreshes(model1_dir, tmp_path, monkeypatch):  # noqa: F811
    import shutil

    from hierface.hierarchy.semantics import semantics_cache_path, write_semantics

    monkeypatch.setenv("HIERFACE_CACHE_DIR", str(tmp_path / "cache"))
    d = tmp_path / "model"
    shutil.copytree(model1_dir, d)
    m = HierarchicalModel.load(d)
    sem = ensure_semantics(m)
    cached = semantics_cache_path(m)
    assert cached.exists() and tmp_path / "cache" in cached.parents
    assert not (d / SEMANTICS_FILE).exists()  # never written into the model directory
    # a stored file is reused as it is ...
    data = json.loads(cached.read_text())
    data["roles"]["eye_open.left"]["r"] = 0.123
    cached.write_text(json.dumps(data))
    assert ensure_semantics(m).get("eye_open", "left").r == pytest.approx(0.123)
    # ... until refreshed, or made for another training of the model
    assert ensure_semantics(m, refresh=True).get("eye_open", "left").r == pytest.approx(sem.get("eye_open", "left").r)
    data = json.loads(cached.read_text())
    data["model_created"] = "1999-01-01"
    data["roles"]["eye_open.left"]["r"] = 0.5
    cached.write_text(json.dumps(data))
    assert ensure_semantics(m).get("eye_open", "left").r == pytest.approx(sem.get("eye_open", "left").r)
    # the model's own file (train, analyse modes) comes first
    _, path = write_semantics(m)
    assert path == d / SEMANTICS_FILE
    data = json.loads(path.read_text())
    data["roles"]["eye_open.left"]["r"] = 0.25
    path.write_text(json.dumps(data))
    assert ensure_semantics(m).get("eye_open", "left").r == pytest.approx(0.25)
    assert isinstance(sem.get("eye_open", "left"), ModeRole)
    mm = mode_map_for(m)
    ref = sem.get("eye_open", "left")
    if ref.reliable:
        assert (mm.eye_close["left"].node, mm.eye_close["left"].mode) == ("left_eye", ref.mode)
        assert mm.eye_close["left"].sign == -ref.sign
