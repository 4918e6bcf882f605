"""Fixtures of the command-line tests: a tiny trained model shared by the bad-input, read-only and interrupt tests."""

from __future__ import annotations

from pathlib import Path

import pytest

#: ``hierface train`` options of the tiny model (model2 with the SAM and HMCM on four observations)
TINY_TRAIN = ["--hierarchy", "model2", "--states", "4", "--max-components", "20", "--observations", "4",
              "--synth", "sam,hmcm"]


@pytest.fixture(scope="session")
def tiny_model(synthetic_corpus, tmp_path_factory) -> Path:
    """model2 with its speech stage, trained once per session on the synthetic speaker's first four observations."""
    from hierface.cli import main

    out = tmp_path_factory.mktemp("tiny_model") / "model"
    assert main(["-q", "train", str(synthetic_corpus.root), "--out", str(out), *TINY_TRAIN]) == 0
    return out
