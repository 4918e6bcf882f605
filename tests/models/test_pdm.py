"""Procrustes alignment and the point distribution model."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from hierface.errors import ModelFileError
from hierface.models.pdm import PointDistributionModel, Pose, align_shapes, fit_similarity, rotation_matrix

SQUARE = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])


def _training_shapes(seed=0, n=40, p=8, noise=1.0, scale_range=(1.0, 1.0)):
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(p, 2)) * 20
    mode = rng.normal(size=(p, 2))
    out = []
    for _ in range(n):
        sh = base + rng.normal() * 3 * mode + rng.normal(size=(p, 2)) * noise * 0.1
        th = rng.uniform(-0.6, 0.6)
        s = rng.uniform(*scale_range)
        out.append(s * sh @ rotation_matrix(th).T + rng.normal(size=2) * 40 + 100)
    return np.array(out)


def test_fit_similarity_square():
    th = 0.3
    dst = 1.5 * SQUARE @ rotation_matrix(th).T + [5.0, -2.0]
    s, R, t = fit_similarity(SQUARE, dst, scale=True)
    assert_allclose(s, 1.5)
    assert_allclose(R, rotation_matrix(th), atol=1e-12)
    assert_allclose(s * SQUARE @ R.T + t, dst, atol=1e-12)
    s, R, t = fit_similarity(SQUARE, dst, scale=False)
    assert s == 1.0
    assert_allclose(R, rotation_matrix(th), atol=1e-12)  # rotation is unaffected by the scale
    # without scale the centroids still coincide
    assert_allclose((SQUARE @ R.T + t).mean(0), dst.mean(0))


def test_fit_similarity_no_reflection():
    mirrored = SQUARE * [-1.0, 1.0]
    _, R, _ = fit_similarity(SQUARE, mirrored, scale=False)
    assert_allclose(np.linalg.det(R), 1.0)


@settings(max_examples=30, deadline=None)
@given(
    theta=st.floats(-np.pi, np.pi),
    tx=st.floats(-500, 500),
    ty=st.floats(-500, 500),
    seed=st.integers(0, 1000),
)
def test_alignment_invariant_to_rotation_translation(theta, tx, ty, seed):
    shapes = _training_shapes(seed, n=12)
    moved = shapes @ rotation_matrix(theta).T + [tx, ty]
    a1, m1 = align_shapes(shapes)
    a2, m2 = align_shapes(moved)
    # the result is defined up to one global rotation: remove it and compare
    _, R, _ = fit_similarity(m2, m1, scale=False)
    assert_allclose(m2 @ R.T, m1, atol=1e-5)
    assert_allclose(a2 @ R.T, a1, atol=1e-5)
    # and the PDM parameters are invariant (up to sign of each mode)
    p1 = PointDistributionModel(energy=1.0).fit(shapes)
    p2 = PointDistributionModel(energy=1.0).fit(moved)
    b1 = p1.encode_many(shapes)[0]
    b2 = p2.encode_many(moved)[0]
    assert_allclose(np.abs(b1[:, :3]), np.abs(b2[:, :3]), atol=1e-4)
    assert_allclose(p1.pca_.eigenvalues_, p2.pca_.eigenvalues_, rtol=1e-6)


def test_aligned_shapes_centred_and_mean_is_their_average():
    aligned, mean = align_shapes(_training_shapes(1))
    assert_allclose(aligned.mean(axis=1), 0.0, atol=1e-9)
    assert_allclose(mean, aligned.mean(axis=0))
    assert_allclose(mean.mean(0), 0.0, atol=1e-9)


def test_scale_off_keeps_size_and_scale_on_removes_it():
    # the same shape at two sizes: without scale alignment size is variation
    small = SQUARE + [10.0, 10.0]
    big = 2.0 * SQUARE @ rotation_matrix(0.5).T
    shapes = np.array([small, big, small, big])
    a_off, m_off = align_shapes(shapes, scale=False)
    size = lambda x: np.sqrt(np.sum((x - x.mean(0)) ** 2))  # noqa: E731
    assert_allclose([size(a) for a in a_off], [size(s) for s in shapes])
    pdm_off = PointDistributionModel(scale=False).fit(shapes)
    assert pdm_off.n_components == 1  # the size difference is the one mode
    a_on, m_on = align_shapes(shapes, scale=True)
    assert_allclose(a_on[0], a_on[1], atol=1e-9)  # identical after scale alignment
    assert_allclose(size(m_on), np.mean([size(s) for s in shapes]))  # model frame in pixels
    pdm_on = PointDistributionModel(scale=True).fit(shapes)
    assert pdm_on.n_components == 0
    b, pose = pdm_on.encode(big)
    assert_allclose(pose.scale / pdm_on.encode(small)[1].scale, 2.0)


def test_recovers_known_pose():
    shapes = _training_shapes(2)
    pdm = PointDistributionModel(energy=1.0).fit(shapes)
    b = np.zeros(pdm.n_components)
    b[0] = pdm.pca_.std_[0]
    model_shape = pdm.decode(b)
    true = Pose(tx=120.0, ty=-30.0, theta=0.7)
    b2, pose = pdm.encode(true.apply(model_shape))
    assert_allclose([pose.tx, pose.ty, pose.theta, pose.scale], [120.0, -30.0, 0.7, 1.0], atol=1e-9)
    assert_allclose(b2, b, atol=1e-9)
    pdm_s = PointDistributionModel(scale=True, energy=1.0).fit(shapes)
    true_s = Pose(tx=5.0, ty=6.0, theta=-1.2, scale=1.7)
    _, pose_s = pdm_s.encode(true_s.apply(pdm_s.mean_shape_))
    assert_allclose([pose_s.tx, pose_s.ty, pose_s.theta, pose_s.scale], [5.0, 6.0, -1.2, 1.7], atol=1e-9)


def test_round_trip_and_energy():
    shapes = _training_shapes(3, noise=2.0)
    full = PointDistributionModel(energy=1.0).fit(shapes)
    for sh in shapes[:5]:
        b, pose = full.encode(sh)
        assert_allclose(full.decode(b, pose), sh, atol=1e-8)
    pdm = PointDistributionModel().fit(shapes)  # 98 %
    assert pdm.n_components < full.n_components
    assert pdm.pca_.explained_energy >= 0.98
    assert_allclose(pdm.decode(np.zeros(pdm.n_components)), pdm.mean_shape_)


@settings(max_examples=20, deadline=None)
@given(theta=st.floats(-3.0, 3.0), s=st.floats(0.1, 10.0), tx=st.floats(-100, 100), ty=st.floats(-100, 100))
def test_pose_invert_apply(theta, s, tx, ty):
    pose = Pose(tx, ty, theta, s)
    pts = np.random.default_rng(0).normal(size=(5, 2))
    assert_allclose(pose.invert(pose.apply(pts)), pts, atol=1e-9)
    assert_allclose(Pose.from_array(pose.as_array()).apply(pts), pose.apply(pts))


def test_errors_and_serialisation():
    shapes = _training_shapes(4)
    pdm = PointDistributionModel(scale=True).fit(shapes)
    with pytest.raises(ValueError, match="shape has 3 points but this model has 8"):
        pdm.encode(np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"\(N, P, 2\)"):
        align_shapes(np.zeros((4, 2)))
    arrays = pdm.to_arrays("brow.")
    pdm2 = PointDistributionModel.from_arrays(arrays, "brow.", source="x.npz")
    assert pdm2.scale is True
    assert_allclose(pdm2.mean_shape_, pdm.mean_shape_)
    b, pose = pdm.encode(shapes[0])
    assert_allclose(pdm2.decode(b, pose), pdm.decode(b, pose))
    bad = dict(arrays, **{"brow.pca.mean": np.zeros(15)})
    with pytest.raises(ModelFileError, match=r"'brow.pca.components' has shape \(\d+, 16\), expected \(\d+, 15\)"):
        PointDistributionModel.from_arrays(bad, "brow.", source="x.npz")


def test_frame_scale_shrinks_the_model_frame_and_round_trips():
    shapes = _training_shapes(5, noise=2.0)
    full = PointDistributionModel(energy=1.0).fit(shapes)
    half = PointDistributionModel(energy=1.0, frame_scale=0.5).fit(shapes)
    assert_allclose(half.mean_shape_, 0.5 * full.mean_shape_, atol=1e-6)
    for sh in shapes[:5]:
        b, pose = half.encode(sh)
        assert pose.scale == pytest.approx(2.0)
        assert_allclose(half.decode(b, pose), sh, atol=1e-8)
        b_full, pose_full = full.encode(sh)
        assert_allclose([pose.tx, pose.ty, pose.theta], [pose_full.tx, pose_full.ty, pose_full.theta], atol=1e-9)
    back = PointDistributionModel.from_arrays(half.to_arrays("p."), "p.")
    assert back.frame_scale == 0.5
    assert "p.frame_scale" not in full.to_arrays("p.")  # unscaled models keep their old file layout
    assert PointDistributionModel.from_arrays(full.to_arrays("p."), "p.").frame_scale == 1.0
    bad = half.to_arrays("p.")
    bad["p.frame_scale"] = np.asarray(7.0)
    with pytest.raises(ModelFileError, match="frame_scale"):
        PointDistributionModel.from_arrays(bad, "p.")
    with pytest.raises(ValueError):
        PointDistributionModel(frame_scale=0.0)


def test_encode_many_equals_encode_per_shape():
    rng = np.random.default_rng(5)
    base = rng.normal(size=(12, 2)) * 10
    shapes = []
    for t in rng.normal(scale=0.3, size=60):
        R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
        shapes.append(base @ R.T * (1 + 0.05 * rng.normal()) + rng.normal(size=2) * 5 + rng.normal(scale=0.3, size=(12, 2)))
    shapes = np.array(shapes)
    for scale in (False, True):
        pdm = PointDistributionModel(scale=scale, energy=0.98, frame_scale=0.7).fit(shapes)
        b, poses = pdm.encode_many(shapes)
        for i in (0, 17, 59):
            bi, pose = pdm.encode(shapes[i])
            np.testing.assert_allclose(b[i], bi, atol=1e-10)
            np.testing.assert_allclose(poses[i], pose.as_array(), atol=1e-12)
    with pytest.raises(ValueError, match="points"):
        pdm.encode_many(shapes[:, :5])
