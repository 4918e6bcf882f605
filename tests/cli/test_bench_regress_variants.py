"""benchmarks/bench_regress_variants.py's parts that need no GRID data: the variant list and the truth measure."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import bench_regress_variants as brv  # noqa: E402


def test_variants_split_outside_json_and_parse():
    assert brv.split_variants('speech_pca, tiny={"hidden": 8, "n_ensemble": 1},mlp_alpha30') == \
        ["speech_pca", 'tiny={"hidden": 8, "n_ensemble": 1}', "mlp_alpha30"]
    assert brv.parse_variant('tiny={"hidden": 8, "n_ensemble": 1}') == ("tiny", {"hidden": 8, "n_ensemble": 1})
    assert brv.parse_variant("speech_pca_deltas_seed2")[1]["seed"] == 2
    with pytest.raises(SystemExit, match="unknown variant"):
        brv.parse_variant("no_such_variant")


def test_truth_splits_demo_split_first_then_seeded_random_sets():
    names = [f"c{i:02d}" for i in range(20)]
    splits = brv.truth_splits(names, folds=4, holdout=3, repeats=4)
    assert splits[0] == ["c17", "c18", "c19"]  # make demo's held-out sentences
    assert len(splits) == 4 and all(len(s) == 3 and len(set(s)) == 3 and set(s) <= set(names) for s in splits)
    assert len({tuple(s) for s in splits}) == 4
    assert brv.truth_splits(names, folds=4, holdout=3, repeats=4) == splits  # seeded
    folds = brv.truth_splits(names, folds=4)
    assert sorted(n for f in folds for n in f) == names  # without a holdout: folds covering every clip


def test_truth_measure_on_the_synthetic_speaker(tiny_model, synthetic_corpus, synthetic_speaker):
    """Per held-out clip, r of regress and select against the generator's opening: folds cover every clip
    once; ``holdout`` N holds out the last N only; the figures are correlations."""
    from hierface.evaluation.speech_eval import synthetic_true_opening
    from hierface.hierarchy.model import HierarchicalModel
    from hierface.synthesis.stage import node_observations, speech_node

    model = HierarchicalModel.load(tiny_model)
    obs = node_observations(model, synthetic_corpus, speech_node(model))
    world = (model, synthetic_corpus, obs, synthetic_true_opening(synthetic_speaker))
    tiny = {"hidden": 8, "n_ensemble": 1, "windows": ((2, 4),)}
    folds = brv.run_truth("tiny", tiny, world, folds=2)
    names = {o.name for o in obs}
    for m in ("regress", "select"):
        assert set(folds[m]["per_clip"]) == names
        r = np.array(list(folds[m]["per_clip"].values()))
        assert np.all(np.abs(r[np.isfinite(r)]) <= 1) and folds[m]["n"] >= len(names) - 1
    last = brv.run_truth("tiny", tiny, world, folds=2, holdout=2)
    assert set(last["select"]["per_clip"]) == {o.name for o in obs[-2:]}
    again = brv.run_truth("tiny", tiny, world, folds=2, holdout=2, repeats=2)
    assert len(again["select"]["split_means"]) == 2 and again["select"]["n"] <= 4
    assert again["select"]["per_split"][0] == last["select"]["per_clip"]  # the first split is the demo's
