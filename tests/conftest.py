"""Shared fixtures: the real data beside the checkout, and small generated media."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _require_shared() -> Path:
    if not SHARED_DATA.is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"CI is set but the shared data is missing at {SHARED_DATA}")
        pytest.skip(f"shared data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (a failure under CI when missing, a skip elsewhere)."""
    return _require_shared()


@pytest.fixture(scope="session")
def grid_train(shared_data: Path) -> Path:
    return shared_data / "grid_s1" / "train"


@pytest.fixture(scope="session")
def grid_clips(grid_train: Path) -> list[Path]:
    """Three real GRID s1 clips (one of them a 74-frame one when present)."""
    names = ["bbaf2n", "bgaa6n", "lrae3s"]
    clips = [grid_train / f"{n}.mpg" for n in names if (grid_train / f"{n}.mpg").exists()]
    if len(clips) < 3:
        clips = sorted(grid_train.glob("*.mpg"))[:3]
    return clips


@pytest.fixture(scope="session")
def synthetic_speaker(tmp_path_factory) -> Path:
    """~36 s of the built-in synthetic speaker (clips, .align files, truth.npz), made once per run."""
    from hierface.synthspeaker.generate import generate_speaker

    out = tmp_path_factory.mktemp("synthetic_speaker")
    generate_speaker(out, minutes=0.6, seed=11, progress=False)
    return out


@pytest.fixture(scope="session")
def synthetic_corpus(synthetic_speaker, tmp_path_factory):
    """The corpus built from :func:`synthetic_speaker`'s clips (dlib landmarks, with alignments)."""
    from hierface.corpus.build import build_corpus

    clips = sorted((synthetic_speaker / "clips").glob("*.mp4"))
    out = tmp_path_factory.mktemp("synthetic_corpus") / "corpus"
    return build_corpus(clips, out, align_dir=synthetic_speaker / "clips", jobs=2, progress=False).corpus


@pytest.fixture(scope="session", autouse=True)
def _private_cache_dir(tmp_path_factory):
    """Derived files hierface caches outside a model (mode semantics) go to a temporary folder, not ~/.cache."""
    old = os.environ.get("HIERFACE_CACHE_DIR")
    os.environ["HIERFACE_CACHE_DIR"] = str(tmp_path_factory.mktemp("hierface_cache"))
    yield
    if old is None:
        os.environ.pop("HIERFACE_CACHE_DIR", None)
    else:
        os.environ["HIERFACE_CACHE_DIR"] = old
