"""A shared, read-only model works, and no command that only reads a model writes into its directory.

Tests may run as root (CI), where ``chmod a-w`` does not stop writes: so besides
making the copy read-only, every test compares the directory's file list, sizes
and modification times before and after.
"""

from __future__ import annotations

import json
import os
import shutil
import stat
from pathlib import Path

import pytest

from hierface.cli import main
from tests.cli.test_bad_inputs import snapshot

#: model2 has no eye or brow nodes: a track on the mouth (any keyframe file makes animate look up the mode map)
KEYFRAMES = '[[track]]\nnode = "mouth"\nmode = 0\nkeys = [{ time = 0.0, value = 0.0 }, { time = 0.5, value = 1.5 }]\n'


def _read_only_copy(src: Path, dst: Path, *, drop_semantics: bool) -> Path:
    shutil.copytree(src, dst)
    if drop_semantics:
        (dst / "semantics.json").unlink()
    for p in [dst, *dst.rglob("*")]:
        p.chmod(p.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    return dst


def _writable_again(d: Path) -> None:
    for p in [d, *d.rglob("*")]:
        p.chmod(p.stat().st_mode | stat.S_IWUSR)


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    d = tmp_path / "cache"
    monkeypatch.setenv("HIERFACE_CACHE_DIR", str(d))
    return d


def test_train_writes_the_mode_semantics(tiny_model):
    sem = json.loads((tiny_model / "semantics.json").read_text())
    manifest = json.loads((tiny_model / "manifest.json").read_text())
    assert sem["format"] == "hierface-semantics" and sem["model_created"] == manifest["created"]
    assert any(r["node"] == "mouth" for r in sem["roles"].values())


@pytest.mark.parametrize("drop_semantics", [False, True], ids=["with-semantics", "older-model-without"])
def test_animate_with_keyframes_never_writes_into_the_model(tiny_model, synthetic_speaker, tmp_path, cache,
                                                            drop_semantics, capsys):
    model = _read_only_copy(tiny_model, tmp_path / "shared_model", drop_semantics=drop_semantics)
    kf = tmp_path / "kf.toml"
    kf.write_text(KEYFRAMES)
    before = snapshot(model)
    try:
        for argv in (["animate", str(model), "--keyframes", str(kf), "--out", str(tmp_path / "a.mp4")],
                     ["animate", str(model), "--speech", str(synthetic_speaker / "clips" / "s001.mp4"),
                      "--keyframes", str(kf), "--out", str(tmp_path / "b.mp4")],
                     ["modes", str(model), "--describe"]):
            assert main(["-q", *argv]) == 0, capsys.readouterr().err
            assert snapshot(model) == before, f"{argv[0]} changed the model directory"
    finally:
        _writable_again(model)
    assert (tmp_path / "a.mp4").stat().st_size > 1000 and (tmp_path / "b.mp4").stat().st_size > 1000
    # an older model's semantics are discovered once and cached outside the model
    cached = list(cache.rglob("*.json"))
    assert len(cached) == (1 if drop_semantics else 0)


def test_analyse_modes_on_a_read_only_model_says_so(tiny_model, tmp_path, cache, capsys):
    if os.geteuid() == 0:
        pytest.skip("root writes into read-only folders; the message needs a real permission error")
    model = _read_only_copy(tiny_model, tmp_path / "shared_model", drop_semantics=True)
    try:
        assert main(["analyse", "modes", str(model)]) != 0
    finally:
        _writable_again(model)
    err = capsys.readouterr().err
    assert "hierface: error:" in err and "read-only" in err
