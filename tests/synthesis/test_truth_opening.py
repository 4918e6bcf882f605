"""Issue 5: HMCM driven by held-out synthetic speech follows the generator's TRUE mouth opening.

A 3-minute synthetic speaker (seed 5; generated once per module, ~75 s) is tracked with dlib,
a mouth-only hierarchy is trained on it, and 4-fold cross-validation over its clips (the
speech synthesisers never see a held-out clip) drives the HMCM with each held-out clip's speech.
The synthesised inner-lip height is compared with the generator's true one
(:func:`hierface.evaluation.speech_eval.truth_opening_correlation`, the same helper the demo
uses). The tracking itself only reaches r ~ 0.90 against the truth (the ceiling).
"""

from __future__ import annotations

import numpy as np
import pytest

MINUTES, SEED = 3.0, 5

MOUTH_ONLY = """
[hierarchy]
name = "mouth_only"
description = "Only the speech-driven mouth (tests)."
scheme = "ibug68"

[[node]]
name = "mouth"
animation = "speech"
landmarks = ["48-67"]
padding = [
  { name = "lip_pad_48", from = [[48, 1.35], [62, -0.175], [66, -0.175]] },
  { name = "lip_pad_51", from = [[51, 1.5], [62, -0.25], [66, -0.25]] },
  { name = "lip_pad_54", from = [[54, 1.35], [62, -0.175], [66, -0.175]] },
  { name = "lip_pad_57", from = [[57, 1.4], [62, -0.2], [66, -0.2]] },
]
"""


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from hierface.corpus.build import build_corpus
    from hierface.evaluation.speech_eval import synthetic_true_opening
    from hierface.hierarchy.build import train_hierarchy
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.hierarchy.spec import load_spec
    from hierface.synthesis.stage import node_observations
    from hierface.synthspeaker.generate import generate_speaker

    out = tmp_path_factory.mktemp("truth_speaker")
    generate_speaker(out / "speaker", minutes=MINUTES, seed=SEED, progress=False)
    clips = sorted((out / "speaker" / "clips").glob("*.mp4"))
    corpus = build_corpus(clips, out / "corpus", align_dir=out / "speaker" / "clips", jobs=2, progress=False).corpus
    spec_path = out / "mouth_only.toml"
    spec_path.write_text(MOUTH_ONLY, encoding="utf-8")
    train_hierarchy(corpus, load_spec(spec_path), out / "model", jobs=2, progress=False)
    model = HierarchicalModel.load(out / "model")
    return model, corpus, node_observations(model, corpus, "mouth"), synthetic_true_opening(out / "speaker")


def _opening(model, c25):
    from hierface.evaluation.speech_eval import NodeGeometry

    nm = model.node_model("mouth")
    sh = np.stack([nm.appearance.decode_shape(c).reshape(-1, 2) for c in c25])
    return NodeGeometry(nm, tuple(model.spec.node("mouth").landmarks)).opening(sh)


def _cv(world, **fit):
    """4-fold CV: per held-out clip, r(own speech) and r(the next held-out clip's speech) vs the truth."""
    from hierface.evaluation.metrics import correlation
    from hierface.evaluation.speech_eval import make_folds, truth_opening_correlation
    from hierface.models.interpolate import downsample_tracks
    from hierface.synthesis.pipeline import SpeechSynthesiser

    model, corpus, obs, true = world
    own, wrong = {}, {}
    for fold in make_folds([o.name for o in obs], 4, seed=0):
        synth = SpeechSynthesiser.fit([o for o in obs if o.name not in fold], node="mouth", methods=["hmcm"],
                                      n_states=40, appearance_energy=0.9, seed=0, **fit)
        own.update(truth_opening_correlation(model, synth, corpus, true, names=fold)["per_observation"])
        for i, name in enumerate(fold):
            n = corpus.observation(name).n_frames
            other = corpus.observation_audio(fold[(i + 1) % len(fold)])
            audio = np.resize(other, len(corpus.observation_audio(name)))  # cut or tiled to length
            c50 = synth.predict(audio, corpus.audio_sample_rate, n_frames=2 * n)
            wrong[name] = correlation(_opening(model, downsample_tracks(c50, n_frames=n)), true[name][:n])
    return own, wrong


def test_tracking_ceiling(world):
    """The encoded training mouths themselves: how closely the tracked mouth follows the truth at all."""
    from hierface.evaluation.metrics import correlation

    model, corpus, obs, true = world
    rs = [correlation(_opening(model, np.nan_to_num(o.appearance)), true[o.name][:len(o.appearance)]) for o in obs]
    assert np.nanmean(rs) > 0.85, np.nanmean(rs)


def test_hmcm_recovers_true_mouth_opening(world):
    # measured (seed 5, 60 clips): thesis mean 0.774 / median 0.801; deltas mean 0.796 / median 0.829;
    # the other clip's speech: far below. See docs/synthesis.md ("Synthetic speaker").
    thesis, _ = _cv(world)
    deltas, wrong = _cv(world, speech_deltas=1)
    names = sorted(thesis)
    assert len(names) >= 50
    t = np.array([thesis[n] for n in names])
    d = np.array([deltas[n] for n in names])
    w = np.array([wrong[n] for n in names])
    print(f"held-out r vs truth, mean/median: thesis {np.nanmean(t):.3f}/{np.nanmedian(t):.3f}, "
          f"deltas {np.nanmean(d):.3f}/{np.nanmedian(d):.3f}, wrong speech {np.nanmean(w):.3f}")
    assert np.nanmean(t) > 0.74
    assert np.nanmedian(d) > 0.8  # the typical held-out sentence
    assert np.nanmean(d) > 0.77
    assert np.nanmean(d) > np.nanmean(t)
    assert np.nanmean(w) < np.nanmean(d) - 0.3
