"""The visual-speech measures of ``evaluate`` on hand-made shapes: amplitude, silence, landmark distance."""

from __future__ import annotations

import numpy as np
import pytest

from hierface.corpus.alignment import AlignedWord
from hierface.evaluation.report import markdown_table
from hierface.evaluation.speech_eval import NodeGeometry, observation_metrics, silent_frames


class _Node:
    """Just enough of a node model for NodeGeometry: the mean shape of the 20 lip points."""

    def __init__(self) -> None:
        self.mean_shape = np.zeros((20, 2))
        self.mean_shape[6] = [40.0, 0.0]  # landmark 54 (index 6 of 48-67) 40 px from 48


def _mouth(opening: np.ndarray) -> np.ndarray:
    """(T, 20, 2) lips: inner top (61-63) at y=0, inner bottom (65-67) at y=opening."""
    s = np.zeros((len(opening), 20, 2))
    s[:, 6, 0] = 40.0
    s[:, [17, 18, 19], 1] = opening[:, None]
    return s


def _decoded(opening, c):
    shape = _mouth(np.asarray(opening, float))
    n = len(opening)
    return {"shape": shape, "luminance": np.zeros((n, 4)), "b_x": np.zeros((n, 2)), "b_l": np.zeros((n, 2)),
            "c": np.asarray(c, float)}


def test_amplitude_silence_lmd_and_modes():
    geom = NodeGeometry(_Node(), tuple(range(48, 68)))
    t = np.arange(50)
    true_open = 4 + 3 * np.sin(t / 4.0)
    c_true = np.stack([true_open, np.cos(t / 3.0)], axis=1)
    truth = _decoded(true_open, c_true)
    half = _decoded(4 + 1.5 * np.sin(t / 4.0), c_true * [0.5, -1.0])  # half the articulation
    silent = np.zeros(50, bool)
    silent[:10] = True
    m = observation_metrics(geom, truth, half, silent=silent)
    assert m["opening_amplitude_ratio"] == pytest.approx(0.5, abs=1e-9)
    assert m["mouth_open_corr"] == pytest.approx(1.0)
    expected_sil = np.abs(1.5 * np.sin(t[:10] / 4.0)).mean()
    assert m["silence_opening_px"] == pytest.approx(expected_sil)
    # landmark distance: 3 of 20 points move by |d| each frame
    d = np.abs(1.5 * np.sin(t / 4.0))
    assert m["lmd_px"] == pytest.approx(3 * d.mean() / 20)
    assert m["lmd_rel"] == pytest.approx(m["lmd_px"] / 40.0)
    assert m["mode1_corr"] == pytest.approx(1.0) and m["mode2_corr"] == pytest.approx(-1.0)
    assert np.isnan(m["mode3_corr"])  # the node has 2 modes only
    assert np.isnan(observation_metrics(geom, truth, half)["silence_opening_px"])  # no alignment, no figure


def test_silent_frames_from_an_alignment():
    words = (AlignedWord("sil", 0.0, 0.5), AlignedWord("bin", 0.5, 0.8), AlignedWord("sil", 0.8, 1.2))
    mask = silent_frames(words, 30, fps=25.0)
    centres = (np.arange(30) + 0.5) / 25
    np.testing.assert_array_equal(mask, (centres < 0.5) | ((centres >= 0.8) & (centres < 1.2)))


def test_report_has_ratios_to_the_mean_mouth():
    def row(shape, lum):
        cell = lambda v: {"mean": v, "std": 0.0}
        return {"n_observations": 3, "rms_shape_px": cell(shape), "rms_luminance": cell(lum), "lmd_px": cell(1.0),
                "rms_c": cell(1.0), "mouth_open_corr": cell(0.5), "av_offset_frames": cell(0.0),
                "opening_amplitude_ratio": cell(1.0), "silence_opening_px": cell(1.0)}
    text = markdown_table({"regress": row(1.2, 4.0), "mean_mouth": row(1.5, 5.0)})
    assert "| regress | 0.800 | 0.800 | 1.000 | 1.000 |" in text
