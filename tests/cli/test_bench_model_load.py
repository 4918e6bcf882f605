"""benchmarks/bench_model_load.py: a child interpreter that cannot load the model ends the run with its error."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_model_load  # noqa: E402


def test_child_failure_is_one_line_naming_the_checkout(tmp_path):
    model = tmp_path / "not_a_model"
    model.mkdir()
    with pytest.raises(SystemExit) as info:
        bench_model_load._child(model, None)
    msg = str(info.value)
    assert msg.startswith(f"loading {model} with this checkout failed: ")
    assert "manifest" in msg  # the loader's own one-line error, not a CalledProcessError
    assert "\n" not in msg


def test_baseline_src_is_named(tmp_path):
    model = tmp_path / "not_a_model"
    model.mkdir()
    src = str(ROOT / "src")
    with pytest.raises(SystemExit, match=f"with the checkout at {src} failed"):
        bench_model_load._child(model, src)
