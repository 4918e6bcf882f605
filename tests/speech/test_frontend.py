"""Speech front ends: the VTLN warp, warped MFCCs, CMVN, the warp selector and saving/loading."""

from __future__ import annotations

import json

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.signal import lfilter

from hierface.errors import ModelFileError
from hierface.speech.frontend import VTLN_WARPS, FrontendError, WarpSelector, check_frontend
from hierface.speech.mfcc import (
    cepstral_mean_variance_normalize,
    mel_filterbank,
    mfcc,
    mfcc_warped,
    vtln_warp_hz,
)
from hierface.speech.model import SpeechModel

SR = 16000
VOWELS = [(300, 2300, 3000), (700, 1200, 2600), (500, 1700, 2500), (350, 800, 2400), (600, 1000, 2500)]


def vowel_speech(scale: float, *, seed: int, f0: float = 120.0, seconds: float = 3.0) -> np.ndarray:
    """A pulse train through three resonators per 0.15 s 'vowel', formants multiplied by ``scale``."""
    rng = np.random.default_rng(seed)
    seg = int(0.15 * SR)
    out = []
    for _ in range(int(seconds / 0.15)):
        f1, f2, f3 = VOWELS[rng.integers(len(VOWELS))]
        x = np.zeros(seg)
        x[:: int(SR / (f0 * rng.uniform(0.9, 1.1)))] = 1.0
        x += 0.01 * rng.standard_normal(seg)
        for f in (f1, f2, f3):
            r, th = np.exp(-np.pi * 80 / SR), 2 * np.pi * f * scale / SR
            x = lfilter([1.0], [1.0, -2 * r * np.cos(th), r * r], x)
        out.append(x * rng.uniform(0.5, 1.0))
    y = np.concatenate(out)
    return (0.3 * y / np.abs(y).max()).astype(np.float64)


def test_warp_is_identity_at_one_and_keeps_band_ends():
    f = np.linspace(0, 8000, 101)
    assert_allclose(vtln_warp_hz(f, 1.0, nyquist_hz=8000), f)
    for a in (0.82, 0.9, 1.1, 1.18):
        w = vtln_warp_hz(f, a, nyquist_hz=8000)
        assert w[0] == 0 and w[-1] == pytest.approx(8000)
        assert np.all(np.diff(w) > 0)
        assert w[10] == pytest.approx(a * f[10])  # linear below the break
    with pytest.raises(ValueError):
        vtln_warp_hz(f, 0.0, nyquist_hz=8000)


def test_warped_filterbank_moves_filters():
    plain = mel_filterbank(n_mels=26, n_fft=512, sample_rate=SR)
    assert_allclose(mel_filterbank(n_mels=26, n_fft=512, sample_rate=SR, warp=1.0), plain)
    down = mel_filterbank(n_mels=26, n_fft=512, sample_rate=SR, warp=0.9)
    # a filter of the warped bank peaks at F / alpha: a higher bin than the plain one
    assert np.argmax(down[5]) > np.argmax(plain[5])
    with pytest.raises(ValueError, match="exact"):
        mel_filterbank(n_mels=26, n_fft=512, sample_rate=SR, warp=0.9, filter_edges="fft_bin")


def test_mfcc_warped_matches_mfcc_per_warp():
    y = vowel_speech(1.0, seed=1, seconds=1.0)
    stack = mfcc_warped(y, warps=[1.0, 0.9], sample_rate=SR, n_frames=50)
    assert stack.shape == (2, 50, 13)
    assert_allclose(stack[0], mfcc(y, sample_rate=SR, n_frames=50))
    assert not np.allclose(stack[1][:, 1:], stack[0][:, 1:])
    assert_allclose(stack[1][:, 0], stack[0][:, 0])  # log energy does not depend on the filterbank
    with pytest.raises(ValueError):
        mfcc_warped(y, warps=[], sample_rate=SR)


def test_kept_warped_filterbanks_are_the_filterbanks_and_read_only():
    """The filterbanks a live stream reuses every 20 ms equal freshly built ones and cannot be changed."""
    from hierface.speech.mfcc import _filterbanks_t

    kept = _filterbanks_t(26, 512, float(SR), 0.0, None, "exact", (0.82, 1.0, 1.18))
    assert kept is _filterbanks_t(26, 512, float(SR), 0.0, None, "exact", (0.82, 1.0, 1.18))
    for fb_t, alpha in zip(kept, (0.82, 1.0, 1.18)):
        assert np.array_equal(fb_t, mel_filterbank(n_mels=26, n_fft=512, sample_rate=SR, warp=alpha).T)
        with pytest.raises(ValueError):
            fb_t[0, 0] = 1.0


def test_cmvn_hand_made():
    x = np.array([[1.0, 5.0, 2.0], [3.0, 5.0, 2.0], [5.0, 5.0, 8.0]])
    z = cepstral_mean_variance_normalize(x)
    assert_allclose(z.mean(axis=0), 0, atol=1e-12)
    assert_allclose(z[:, 0].std(), 1.0)
    assert_allclose(z[:, 1], 0.0)  # a constant column stays 0, not NaN
    assert_allclose(cepstral_mean_variance_normalize(3.0 * x + 7.0), z)  # gain and offset free


def test_selector_finds_the_inverse_formant_scale():
    train = np.concatenate([cepstral_mean_variance_normalize(mfcc(vowel_speech(1.0, seed=s), sample_rate=SR))
                            for s in range(8)])
    sel = WarpSelector(n_components=8).fit(train)
    assert 1.0 in VTLN_WARPS and min(VTLN_WARPS) == 0.82 and max(VTLN_WARPS) == 1.18
    for scale, expect in ((1.15, (0.85, 0.88)), (0.87, (1.12, 1.15, 1.18)), (1.0, (1.0,))):
        y = vowel_speech(scale, seed=100, f0=200.0)
        cands = [cepstral_mean_variance_normalize(f) for f in mfcc_warped(y, warps=VTLN_WARPS, sample_rate=SR)]
        alpha = VTLN_WARPS[sel.choose(cands)]
        assert min(abs(alpha - e) for e in expect) <= 0.031, (scale, alpha)


def test_log_likelihood_matches_sklearn():
    from sklearn.mixture import GaussianMixture

    X = np.random.default_rng(0).standard_normal((400, 3))
    sel = WarpSelector(n_components=4).fit(X)
    g = GaussianMixture(4, covariance_type="diag", reg_covar=1e-4, max_iter=200, random_state=0).fit(X)
    assert_allclose(sel.frame_log_likelihood(X[:20]), g.score_samples(X[:20]), rtol=1e-6)


def _recordings(scale: float, n: int, seed0: int) -> list[np.ndarray]:
    return [vowel_speech(scale, seed=seed0 + i) for i in range(n)]


@pytest.mark.parametrize("frontend", ["vtln", "vtln-cmvn"])
def test_vtln_model_round_trip_and_choice(frontend):
    model = SpeechModel(frontend=frontend).fit(_recordings(1.0, 6, 0), sample_rate=SR)
    assert np.all(np.abs(model.training_warps_ - 1.0) <= 0.031)
    other = vowel_speech(1.15, seed=50, f0=210.0)
    b = model.transform(other, sample_rate=SR)
    assert model.last_warp_ < 0.95
    again = SpeechModel.from_arrays(model.to_arrays())
    assert again.frontend == frontend
    assert_allclose(again.transform(other, sample_rate=SR), b)
    with pytest.raises(ValueError, match="audio"):
        again.transform_features(np.zeros((10, 13)))
    arrays = model.to_arrays()
    del arrays["speech.vtln.means"]
    with pytest.raises(ModelFileError, match="VTLN"):
        SpeechModel.from_arrays(arrays)


def test_cmvn_model_and_old_config_reads_as_cmn():
    recs = _recordings(1.0, 4, 0)
    cmvn = SpeechModel(frontend="cmvn").fit(recs, sample_rate=SR)
    feats = cmvn.features(recs[0], sample_rate=SR)
    assert_allclose(feats.std(axis=0)[1:], 1.0, rtol=1e-9)
    cmn = SpeechModel().fit(recs, sample_rate=SR)
    arrays = cmn.to_arrays()
    config = json.loads(str(arrays["speech.config"]))
    del config["params"]["frontend"]  # as a model saved before front ends existed
    arrays["speech.config"] = np.asarray(json.dumps(config))
    old = SpeechModel.from_arrays(arrays)
    assert old.frontend == "cmn"
    assert_allclose(old.transform(recs[1], sample_rate=SR), cmn.transform(recs[1], sample_rate=SR))
    config["params"]["frontend"] = "magic"
    arrays["speech.config"] = np.asarray(json.dumps(config))
    with pytest.raises(ModelFileError, match="front end"):
        SpeechModel.from_arrays(arrays)


def test_unknown_frontend_is_refused():
    assert check_frontend("vtln") == "vtln"
    with pytest.raises(FrontendError, match="choose from"):
        SpeechModel(frontend="nope").fit(_recordings(1.0, 2, 0), sample_rate=SR)


def test_phone_class_tracks_hand_made():
    from hierface.speech.phones import PHONE_CLASSES, phone_class_tracks

    names = list(PHONE_CLASSES)
    segs = [("SIL", 0, 3), ("B", 4, 5), ("AA", 6, 9), ("NSN", 10, 11)]  # 10 ms frames, inclusive
    t = phone_class_tracks(segs, 6)
    assert t.shape == (6, len(PHONE_CLASSES))
    assert_allclose(t[:2].sum(axis=1), 0.0)  # silence
    assert t[2, names.index("bilabial")] == 1.0
    assert t[3, names.index("open")] == 1.0 and t[4, names.index("open")] == 1.0
    assert_allclose(t[5], 0.0)  # noise counts as silence


def test_phone_decoder_on_real_speech(shared_data):
    pytest.importorskip("pocketsphinx")
    from hierface.speech.audio import load_speech
    from hierface.speech.phones import decode_phones

    y, sr = load_speech(shared_data / "grid_other" / "brbk7n.mpg")  # "bin red by k seven now"
    phones = [p for p, _, _ in decode_phones(y, sample_rate=sr)]
    assert phones[0] == "SIL" and phones[-1] == "SIL"
    voiced = [p for p in phones if p != "SIL"]
    assert 12 <= len(voiced) <= 30
    assert {"EH", "AY"} <= set(voiced) and ({"B", "P"} & set(voiced))  # red/seven, by; a bilabial


def test_phones_front_end_appends_tracks_and_refuses_streaming(shared_data):
    pytest.importorskip("pocketsphinx")
    from hierface.errors import HierfaceError
    from hierface.live.features import StreamingSpeech
    from hierface.speech.phones import PHONE_CLASSES

    recs = _recordings(1.0, 3, 0)
    sm = SpeechModel(frontend="phones").fit(recs, sample_rate=SR)
    f = sm.features(recs[0], sample_rate=SR)
    assert f.shape[1] == sm.n_features == 13 + len(PHONE_CLASSES)
    assert set(np.unique(f[:, 13:])) <= {0.0, 1.0, 2.0}  # scaled fractions of 10 ms frames in a class
    again = SpeechModel.from_arrays(sm.to_arrays())
    assert_allclose(again.transform(recs[1], sample_rate=SR), sm.transform(recs[1], sample_rate=SR))
    with pytest.raises(HierfaceError, match="cannot be streamed"):
        StreamingSpeech(sm, None)


def test_energy_floor_tames_digital_silence():
    from hierface.speech.frontend import ENERGY_RANGE, floor_energy

    f = np.array([[-23.0, 0.0], [-2.0, 1.0], [-1.0, 2.0]])
    g = floor_energy(f)
    assert_allclose(g[:, 0], [-1.0 - ENERGY_RANGE, -2.0, -1.0])
    assert_allclose(g[:, 1], f[:, 1])
    assert ENERGY_RANGE == pytest.approx(np.log(1e5))
    # a recording with digital silence: cmvn floors it, cmn (the thesis, and old models) does not
    y = vowel_speech(1.0, seed=3)
    y[:8000] = 0.0
    cmvn = SpeechModel(frontend="cmvn").fit([y, vowel_speech(1.0, seed=4)], sample_rate=SR)
    e = cmvn.features(y, sample_rate=SR)[:, 0]
    raw = mfcc(y, sample_rate=SR)[:, 0]
    assert raw[:10].max() < raw.max() - 15  # the silence is far below the speech
    assert_allclose(e[:20], e[:20].min())  # floored: one value through the silence
    assert e[:20].min() > -3.0  # not a many-sigma outlier after the variance division
    cmn = SpeechModel().fit([y, vowel_speech(1.0, seed=4)], sample_rate=SR)
    assert_allclose(cmn.features(y, sample_rate=SR)[:, 0], raw - raw.mean())
