"""SpeechModel: MFCC -> CMN -> PCA (98 %) on real GRID audio; saving and loading."""

from __future__ import annotations

import logging
import os

import av
import numpy as np
import pytest
from numpy.testing import assert_allclose

from hierface.errors import AudioError, ModelFileError
from hierface.io.files import read_npz, write_npz
from hierface.speech.audio import load_speech
from hierface.speech.mfcc import mfcc, n_frames_for_video
from hierface.speech.model import SpeechModel

from tests.conftest import SHARED_DATA as DATA  # noqa: E402  (the one place that knows where the data is)
GRID = DATA / "grid_s1" / "train"
log = logging.getLogger(__name__)


@pytest.fixture(scope="module")
def grid_clips() -> list[tuple[np.ndarray, int]]:
    """(16 kHz signal, number of video frames) for 8 GRID clips."""
    files = sorted(GRID.glob("*.mpg"))[::20][:8]
    if len(files) < 8:
        if os.environ.get("CI"):
            pytest.fail(f"GRID data missing under {GRID}")
        pytest.skip(f"GRID data missing under {GRID}")
    out = []
    for f in files:
        y, sr = load_speech(f)
        assert sr == 16000
        with av.open(str(f)) as c:
            n_video = sum(1 for _ in c.decode(video=0))
        out.append((y, n_video))
    return out


@pytest.fixture(scope="module")
def fitted(grid_clips) -> SpeechModel:
    train = grid_clips[:6]
    return SpeechModel().fit(
        [y for y, _ in train], sample_rate=16000, n_frames=[n_frames_for_video(n) for _, n in train]
    )


@pytest.mark.realdata
def test_component_count_at_98_percent_is_plausible(fitted, grid_clips):
    k = fitted.n_components_
    log.info("GRID: %d components hold %.4f of the speech variance", k, fitted.explained_energy_)
    # the thesis reports 10 at 98 %; 13-D log-energy MFCCs give about that
    assert 6 <= k <= 13
    assert fitted.explained_energy_ >= 0.98
    assert fitted.pca_.n_components_for_energy(0.98) == k
    assert fitted.n_frames_ == sum(2 * n for _, n in grid_clips[:6])
    # one fewer component would not reach 98 %
    lam = fitted.pca_.eigenvalues_
    assert lam[: k - 1].sum() < 0.98 * fitted.pca_.total_variance_


@pytest.mark.realdata
def test_transform_gives_two_rows_per_video_frame(fitted, grid_clips):
    for y, n_video in grid_clips[6:]:
        b = fitted.transform(y, sample_rate=16000, n_frames=n_frames_for_video(n_video))
        assert b.shape == (2 * n_video, fitted.n_components_)
        assert b.dtype == np.float64 and np.all(np.isfinite(b))
        # held-out speech parameters have about the training spread (same speaker)
        ratio = b.std(axis=0)[:3] / fitted.pca_.std_[:3]
        assert np.all((ratio > 0.5) & (ratio < 2.0))


@pytest.mark.realdata
def test_transform_resamples_other_rates(fitted, grid_clips):
    from scipy.signal import resample_poly

    y, n_video = grid_clips[6]
    y44 = resample_poly(y.astype(np.float64), 441, 160)
    b16 = fitted.transform(y, sample_rate=16000, n_frames=150)
    b44 = fitted.transform(y44, sample_rate=44100, n_frames=150)
    assert b44.shape == b16.shape
    # a round trip through 44.1 kHz changes the features only a little
    assert np.corrcoef(b16[:, 0], b44[:, 0])[0, 1] > 0.99


@pytest.mark.realdata
def test_save_and_load_round_trip(fitted, grid_clips, tmp_path):
    path = tmp_path / "speech.npz"
    write_npz(path, fitted.to_arrays())
    loaded = SpeechModel.from_arrays(read_npz(path), source=str(path))
    assert loaded.get_params() == fitted.get_params()
    assert loaded.n_components_ == fitted.n_components_
    y, n_video = grid_clips[7]
    assert_allclose(loaded.transform(y, sample_rate=16000, n_frames=150),
                    fitted.transform(y, sample_rate=16000, n_frames=150), atol=1e-12)


@pytest.mark.realdata
def test_fit_on_precomputed_mfcc_equals_fit_on_signals(fitted, grid_clips):
    tracks = [mfcc(y, sample_rate=16000, n_frames=2 * n) for y, n in grid_clips[:6]]
    other = SpeechModel().fit(tracks)
    assert other.n_components_ == fitted.n_components_
    assert_allclose(other.pca_.eigenvalues_, fitted.pca_.eigenvalues_, rtol=1e-9)
    y, _ = grid_clips[7]
    assert_allclose(other.transform_features(mfcc(y, sample_rate=16000, n_frames=150)),
                    fitted.transform(y, sample_rate=16000, n_frames=150), atol=1e-9)


def _toy_model() -> SpeechModel:
    rng = np.random.default_rng(0)
    sigs = [rng.normal(scale=0.1, size=16000) * np.repeat(rng.uniform(0.1, 1, 50), 320) for _ in range(3)]
    return SpeechModel(energy=0.9).fit(sigs, sample_rate=16000)


def test_settings_are_kept_and_fit_returns_self():
    m = SpeechModel(n_mfcc=12, n_mels=24, preemphasis=0.0)
    rng = np.random.default_rng(1)
    assert m.fit([rng.normal(scale=0.1, size=8000)], sample_rate=16000) is m
    assert m.get_params()["n_mfcc"] == 12 and m.energy == 0.98
    assert m.pca_.n_features == 12


def test_cmn_makes_the_model_blind_to_recording_gain():
    m = _toy_model()
    x = np.random.default_rng(2).normal(scale=0.05, size=16000) * np.repeat(np.linspace(0.1, 1, 50), 320)
    # (1e-5: the signal is held as float32)
    assert_allclose(m.transform(3.0 * x, sample_rate=16000), m.transform(x, sample_rate=16000), atol=1e-5)


def test_bad_input_and_bad_files():
    m = _toy_model()
    with pytest.raises(AudioError, match="silent"):
        m.transform(np.zeros(16000), sample_rate=16000)
    with pytest.raises(AudioError, match="at least"):
        m.transform(np.ones(500) * 0.1, sample_rate=16000)
    with pytest.raises(ValueError, match="n_mfcc"):
        m.transform_features(np.zeros((10, 5)))
    with pytest.raises(ValueError, match="sample_rate"):
        SpeechModel().fit([np.ones(16000)])
    with pytest.raises(RuntimeError, match="not fitted"):
        SpeechModel().transform(np.ones(16000), sample_rate=16000)
    arrays = m.to_arrays()
    bad = dict(arrays)
    bad["speech.config"] = np.asarray(str(arrays["speech.config"]).replace('"version": 1', '"version": 99'))
    with pytest.raises(ModelFileError, match="version"):
        SpeechModel.from_arrays(bad, source="x.npz")
    missing = {k: v for k, v in arrays.items() if not k.endswith("components")}
    with pytest.raises(ModelFileError, match="components"):
        SpeechModel.from_arrays(missing, source="x.npz")
    with pytest.raises(ModelFileError, match="not a hierface speech model"):
        SpeechModel.from_arrays({}, source="x.npz")
