"""The bad-input suite: every command against a table of malformed inputs.

For each case: a non-zero exit, exactly one ``hierface: error:`` line that
names the input, no traceback, and nothing changed in the model, the corpus or
any output folder that existed before. Inputs are tiny and made here (a model
trained once on four observations of the synthetic speaker). Cases that belong
to another engineer's item of issue 18 and still fail are strict xfails naming
the item, so they turn into failures once it is fixed.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from hierface.cli import main

# ------------------------------------------------------------------ fixtures


@dataclass
class Env:
    """What a case may use: the model (a private copy when the case damages it), corpus, a clip, a scratch folder."""

    model: Path
    corpus: Path
    clip: Path
    tmp: Path


def snapshot(*roots: Path) -> dict[str, tuple]:
    """Every file and folder under ``roots``: (kind, size, mtime_ns), keyed by path."""
    out = {}
    for root in roots:
        if not root.exists():
            out[str(root)] = ("absent",)
            continue
        for p in [root, *sorted(root.rglob("*"))] if root.is_dir() else [root]:
            st = p.lstat()
            out[str(p)] = ("dir" if p.is_dir() else "file", 0 if p.is_dir() else st.st_size, st.st_mtime_ns)
    return out


def run_cli(argv: list[str], capsys) -> tuple[int, str]:
    """Run ``hierface ARGV`` in this process; an escaping exception is a failure (it would be a traceback)."""
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse
        code = exc.code if isinstance(exc.code, int) else 1
    except BaseException as exc:  # noqa: BLE001 - any escape is the defect under test
        pytest.fail(f"hierface {' '.join(argv)} raised {type(exc).__name__}: {exc} (a traceback, not one line)")
    return code, capsys.readouterr().err


def run_subprocess(argv: list[str], *, timeout: float = 60) -> tuple[int, str]:
    """Run ``hierface ARGV`` as a child process (for commands that would serve forever if they did not fail)."""
    proc = subprocess.run([sys.executable, "-m", "hierface.cli", *argv], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "PYTHONWARNINGS": "ignore"})
    return proc.returncode, proc.stderr


# ------------------------------------------------------------------ making malformed inputs


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def edit_manifest(model: Path, change: Callable[[dict], object]) -> None:
    """Change the model's manifest in place (``change`` edits the dict; what it returns is ignored)."""
    m = json.loads((model / "manifest.json").read_text())
    change(m)
    (model / "manifest.json").write_text(json.dumps(m))


def member_span(path: Path, member: str) -> tuple[int, int]:
    """(offset, size) of a stored zip member's bytes in the file."""
    with zipfile.ZipFile(path) as zf, open(path, "rb") as fh:
        info = zf.getinfo(member)
        fh.seek(info.header_offset)
        local = fh.read(30)
        start = info.header_offset + 30 + int.from_bytes(local[26:28], "little") + int.from_bytes(local[28:30], "little")
        return start, info.file_size


def patch_member(path: Path, member: str, at: int, data: bytes) -> None:
    """Overwrite bytes of a stored member (``at`` counted from the end of its .npy header when >= 0)."""
    start, size = member_span(path, member)
    raw = bytearray(path.read_bytes())
    header_end = raw.index(b"\n", start) + 1
    pos = header_end + at
    assert pos + len(data) <= start + size
    raw[pos:pos + len(data)] = data
    path.write_bytes(bytes(raw))


def flip_bytes(path: Path, member: str) -> None:
    start, size = member_span(path, member)
    raw = bytearray(path.read_bytes())
    mid = start + size // 2
    raw[mid:mid + 4] = bytes(b ^ 0xFF for b in raw[mid:mid + 4])
    path.write_bytes(bytes(raw))


def huge_components(path: Path) -> None:
    patch_member(path, "lum.components.npy", 64, np.full(4, 1e30).tobytes())


def damage_header(path: Path) -> None:
    start, _ = member_span(path, "glm.pca.components.npy")
    raw = bytearray(path.read_bytes())
    i = raw.index(b"{'descr'", start)
    raw[i:i + 2] = b"{{"  # the header's Python literal no longer parses
    path.write_bytes(bytes(raw))


def stimulus_folder(tmp: Path, change: Callable[[dict], None]) -> Path:
    d = tmp / "stim"
    (d / "stimuli").mkdir(parents=True)
    (d / "stimuli" / "a.mp4").write_bytes(b"\0" * 16)
    entry = {"id": "t1.real.72x75", "tuple_id": "t1", "tuple": {"audio": "bin", "video": "gin", "mcgurk": "din"},
             "type": "real", "size": "72x75", "width": 72, "height": 75, "file": "stimuli/a.mp4", "duration_s": 1.0}
    change(entry)
    write(d / "manifest.json", json.dumps({"format": "hierface-mcgurk-stimuli", "version": 1,
                                           "stimuli": [entry], "examples": []}))
    return d


# ------------------------------------------------------------------ the table


@dataclass
class Case:
    id: str
    argv: Callable[[Env], list[str]]
    names: Callable[[Env], str]  # what the error line must mention
    prepare: Callable[[Env], None] | None = None
    damages_model: bool = False
    subprocess: bool = False
    xfail: str | None = None


def _kf(env: Env, text: str) -> str:
    return str(write(env.tmp / "kf.toml", text))


def _model_file(env: Env, rel: str) -> Path:
    return env.model / rel


CASES = [
    # --out naming an existing file or an unwritable place (item 6)
    Case("corpus-build-out-is-file", lambda e: ["corpus", "build", str(e.clip), "--out", str(e.tmp / "f.txt")],
         lambda e: str(e.tmp / "f.txt"), prepare=lambda e: write(e.tmp / "f.txt", "x")),
    Case("corpus-build-out-under-file", lambda e: ["corpus", "build", str(e.clip), "--out", str(e.tmp / "f.txt" / "c")],
         lambda e: str(e.tmp / "f.txt"), prepare=lambda e: write(e.tmp / "f.txt", "x")),
    Case("animate-out-is-folder", lambda e: ["animate", str(e.model), "--seconds", "1", "--out", str(e.tmp / "d")],
         lambda e: str(e.tmp / "d"), prepare=lambda e: (e.tmp / "d").mkdir()),
    Case("animate-out-under-file", lambda e: ["animate", str(e.model), "--seconds", "1",
                                              "--out", str(e.tmp / "f.txt" / "a.mp4")],
         lambda e: str(e.tmp / "f.txt"), prepare=lambda e: write(e.tmp / "f.txt", "x")),
    Case("evaluate-out-is-file", lambda e: ["evaluate", str(e.corpus), "--model", str(e.model), "--folds", "2",
                                            "--out", str(e.tmp / "f.txt")],
         lambda e: str(e.tmp / "f.txt"), prepare=lambda e: write(e.tmp / "f.txt", "x")),
    Case("evaluate-out-under-file", lambda e: ["evaluate", str(e.corpus), "--model", str(e.model), "--folds", "2",
                                               "--out", str(e.tmp / "f.txt" / "ev")],
         lambda e: str(e.tmp / "f.txt"), prepare=lambda e: write(e.tmp / "f.txt", "x")),
    Case("train-out-is-file", lambda e: ["train", str(e.corpus), "--out", str(e.tmp / "f.txt")],
         lambda e: str(e.tmp / "f.txt"), prepare=lambda e: write(e.tmp / "f.txt", "x")),
    Case("reconstruct-out-is-folder", lambda e: ["reconstruct", str(e.model), "--observation", "s000",
                                                 "--out", str(e.tmp / "d")],
         lambda e: str(e.tmp / "d"), prepare=lambda e: (e.tmp / "d").mkdir()),
    Case("modes-out-under-file", lambda e: ["modes", str(e.model), "--node", "mouth",
                                            "--out", str(e.tmp / "f.txt" / "m.png")],
         lambda e: str(e.tmp / "f.txt"), prepare=lambda e: write(e.tmp / "f.txt", "x")),
    Case("select-k-out-is-file", lambda e: ["select-k", str(e.model), "--ks", "2", "--out", str(e.tmp / "f.txt")],
         lambda e: str(e.tmp / "f.txt"), prepare=lambda e: write(e.tmp / "f.txt", "x")),
    Case("analyse-blinks-out-is-file", lambda e: ["analyse", "blinks", str(e.model), "--out", str(e.tmp / "f.txt")],
         lambda e: str(e.tmp / "f.txt"), prepare=lambda e: write(e.tmp / "f.txt", "x")),
    Case("analyse-trajectory-out-is-folder", lambda e: [
        "analyse", "trajectory", str(e.model), "--observation", "s000", "--node", "mouth", "--mode", "0",
        "--out", str(e.tmp / "d")], lambda e: str(e.tmp / "d"), prepare=lambda e: (e.tmp / "d").mkdir()),
    Case("mcgurk-build-out-is-file", lambda e: ["mcgurk", "build", "--model", str(e.model), "--tuples",
                                                str(_examples() / "mcgurk_grid_tuples.toml"), "--out", str(e.tmp / "f.txt")],
         lambda e: str(e.tmp / "f.txt"), prepare=lambda e: write(e.tmp / "f.txt", "x")),
    Case("mcgurk-analyse-out-is-file", lambda e: ["mcgurk", "analyse", "--db", str(e.tmp / "r.sqlite"), "--tuples",
                                                  str(_examples() / "mcgurk_grid_tuples.toml"),
                                                  "--out", str(e.tmp / "f.txt")],
         lambda e: str(e.tmp / "f.txt"), prepare=lambda e: write(e.tmp / "f.txt", "x")),
    Case("synth-speaker-out-is-file", lambda e: ["synth-speaker", "--out", str(e.tmp / "f.txt"), "--minutes", "0.1"],
         lambda e: str(e.tmp / "f.txt"), prepare=lambda e: write(e.tmp / "f.txt", "x")),
    Case("corpus-info-not-a-corpus", lambda e: ["corpus", "info", str(e.tmp / "d")], lambda e: str(e.tmp / "d"),
         prepare=lambda e: (e.tmp / "d").mkdir()),
    Case("corpus-show-out-is-folder", lambda e: ["corpus", "show", str(e.corpus), "--frame", "3",
                                                 "--out", str(e.tmp / "d")],
         lambda e: str(e.tmp / "d"), prepare=lambda e: (e.tmp / "d").mkdir()),
    Case("corpus-export-landmarks-out-is-folder", lambda e: ["corpus", "export-landmarks", str(e.corpus),
                                                             "--out", str(e.tmp / "d")],
         lambda e: str(e.tmp / "d"), prepare=lambda e: (e.tmp / "d").mkdir()),
    # lengths (item 6)
    *[Case(f"animate-seconds-{v}", lambda e, v=v: ["animate", str(e.model), "--seconds", v,
                                                    "--out", str(e.tmp / "a.mp4")], lambda e: "--seconds")
      for v in ("nan", "inf", "1e7", "-1")],
    Case("keyframes-duration-1e9", lambda e: ["animate", str(e.model), "--keyframes",
                                              _kf(e, "duration = 1e9\n"), "--out", str(e.tmp / "a.mp4")],
         lambda e: "kf.toml"),
    Case("keyframes-hold-1e9", lambda e: ["animate", str(e.model), "--keyframes", _kf(
        e, '[[behaviour]]\ntype = "blink"\ntime = 0.5\nhold = 1e9\nintensity = 3.0\n'), "--out", str(e.tmp / "a.mp4")],
         lambda e: "kf.toml"),
    Case("keyframes-time-1e9", lambda e: ["animate", str(e.model), "--keyframes", _kf(
        e, '[[behaviour]]\ntype = "blink"\ntime = 1e9\nintensity = 3.0\n'), "--out", str(e.tmp / "a.mp4")],
         lambda e: "kf.toml"),
    Case("evaluate-folds-abc", lambda e: ["evaluate", str(e.corpus), "--model", str(e.model), "--folds", "abc",
                                          "--out", str(e.tmp / "ev")], lambda e: "--folds"),
    # model manifests (item 6)
    Case("manifest-not-an-object", lambda e: ["animate", str(e.model), "--seconds", "1", "--out", str(e.tmp / "a.mp4")],
         lambda e: "manifest.json", prepare=lambda e: (e.model / "manifest.json").write_text("[1, 2, 3]"), damages_model=True),
    Case("train-over-a-manifest-not-an-object", lambda e: ["train", str(e.corpus), "--out", str(e.model)],
         lambda e: str(e.model), prepare=lambda e: (e.model / "manifest.json").write_text('"a string"'),
         damages_model=True),
    Case("manifest-n-frames-string", lambda e: ["modes", str(e.model), "--describe"], lambda e: "n_frames",
         prepare=lambda e: edit_manifest(e.model, lambda m: m.update(n_frames="835")), damages_model=True),
    Case("manifest-nodes-a-list", lambda e: ["modes", str(e.model), "--describe"], lambda e: "nodes",
         prepare=lambda e: edit_manifest(e.model, lambda m: m.update(nodes=[])), damages_model=True),
    Case("manifest-node-count-wrong-type", lambda e: ["modes", str(e.model), "--describe"], lambda e: "luminance",
         prepare=lambda e: edit_manifest(e.model, lambda m: m["nodes"]["mouth"].update(luminance="20")),
         damages_model=True),
    Case("manifest-spec-wrong-type", lambda e: ["modes", str(e.model), "--describe"], lambda e: "spec",
         prepare=lambda e: edit_manifest(e.model, lambda m: m.update(spec="model2")), damages_model=True),
    Case("manifest-checksums-wrong-type", lambda e: ["modes", str(e.model), "--describe"], lambda e: "checksums",
         prepare=lambda e: edit_manifest(e.model, lambda m: m.update(checksums=[1])), damages_model=True),
    # damaged or tampered arrays (items 6 and 2)
    Case("node-npy-header-damaged", lambda e: ["modes", str(e.model), "--describe"], lambda e: "mouth.npz",
         prepare=lambda e: damage_header(_model_file(e, "nodes/mouth.npz")), damages_model=True),
    Case("node-bytes-flipped", lambda e: ["animate", str(e.model), "--seconds", "1", "--out", str(e.tmp / "a.mp4")],
         lambda e: "face.npz", prepare=lambda e: flip_bytes(_model_file(e, "nodes/face.npz"), "hue.components.npy"),
         damages_model=True),
    Case("node-huge-finite-values", lambda e: ["animate", str(e.model), "--seconds", "1", "--out", str(e.tmp / "a.mp4")],
         lambda e: "mouth.npz", prepare=lambda e: huge_components(_model_file(e, "nodes/mouth.npz")),
         damages_model=True),
    Case("lut-values-flipped", lambda e: ["animate", str(e.model), "--seconds", "1", "--out", str(e.tmp / "a.mp4")],
         lambda e: "mouth.values.npy", damages_model=True,
         prepare=lambda e: _flip_file(_model_file(e, "lut/mouth.values.npy"))),
    Case("speech-stage-flipped", lambda e: ["animate", str(e.model), "--speech", str(e.clip),
                                            "--out", str(e.tmp / "a.mp4")],
         lambda e: "hmcm.npz", damages_model=True,
         prepare=lambda e: flip_bytes(_model_file(e, "speech/hmcm.npz"), "train_app.npy")),
    Case("model-missing", lambda e: ["reconstruct", str(e.tmp / "nomodel"), "--observation", "s000",
                                     "--out", str(e.tmp / "r.mp4")], lambda e: "nomodel"),
    # the experiment's stimulus manifest (item 6); `serve` would listen forever if the check let it through
    Case("stimulus-entry-without-file", lambda e: ["mcgurk", "serve", str(e.tmp / "stim"), "--db",
                                                   str(e.tmp / "r.sqlite"), "--port", "0"],
         lambda e: "manifest.json", prepare=lambda e: stimulus_folder(e.tmp, lambda d: d.pop("file")), subprocess=True),
    Case("stimulus-width-not-integer", lambda e: ["mcgurk", "serve", str(e.tmp / "stim"), "--db",
                                                  str(e.tmp / "r.sqlite"), "--port", "0"],
         lambda e: "width", prepare=lambda e: stimulus_folder(e.tmp, lambda d: d.update(width="wide")),
         subprocess=True),
    # other engineers' items, as they are on this branch
    Case("corpus-build-truncated-video", lambda e: ["corpus", "build", str(e.tmp / "cut.mp4"), "--out",
                                                    str(e.tmp / "c")], lambda e: "cut.mp4",
         prepare=lambda e: (e.tmp / "cut.mp4").write_bytes(e.clip.read_bytes()[:20_000]), subprocess=True),
    Case("corpus-build-bad-alignment-dir-writes-nothing", lambda e: [
        "corpus", "build", str(e.clip), "--out", str(e.tmp / "c"), "--align-dir", str(e.tmp / "no_such_dir")],
        lambda e: "no_such_dir", subprocess=True),
    Case("mcgurk-serve-port-in-use", lambda e: ["mcgurk", "serve", str(_real_stimuli(e)), "--db",
                                                str(e.tmp / "r.sqlite"), "--port", str(_busy_port(e))],
         lambda e: "port", subprocess=True),
]


def _examples() -> Path:
    return Path(__file__).resolve().parents[2] / "examples"


def _flip_file(path: Path) -> None:
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))


_HELD: list[socket.socket] = []


def _busy_port(env: Env) -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    _HELD.append(s)
    return s.getsockname()[1]


def _real_stimuli(env: Env) -> Path:
    return stimulus_folder(env.tmp, lambda d: None)


@pytest.fixture
def env(tiny_model, synthetic_corpus, synthetic_speaker, tmp_path) -> Env:
    return Env(tiny_model, Path(synthetic_corpus.root), synthetic_speaker / "clips" / "s001.mp4", tmp_path)


@pytest.mark.parametrize("case", [pytest.param(c, id=c.id, marks=[pytest.mark.xfail(strict=True, reason=c.xfail)]
                                               if c.xfail else []) for c in CASES])
def test_bad_input_gives_one_line(case: Case, env: Env, capsys):
    if case.damages_model:
        private = env.tmp / "model_copy"
        shutil.copytree(env.model, private)
        env = Env(private, env.corpus, env.clip, env.tmp)
    if case.prepare:
        case.prepare(env)
    argv = case.argv(env)
    watched = [env.model, env.corpus, *(Path(a) for a in argv if a.startswith(str(env.tmp)))]
    before = snapshot(*watched)
    try:
        code, err = run_subprocess(argv) if case.subprocess else run_cli(argv, capsys)
    finally:
        while _HELD:
            _HELD.pop().close()
    lines = [ln for ln in err.splitlines() if ln.startswith("hierface: error:")]
    assert code != 0, f"exit 0 for {argv}\n{err}"
    assert "Traceback" not in err, err
    assert len(lines) == 1, f"expected one 'hierface: error:' line, got:\n{err}"
    assert case.names(env) in lines[0], f"the error does not name {case.names(env)!r}: {lines[0]}"
    assert snapshot(*watched) == before, "the command changed the model, the corpus or an existing output"


# ------------------------------------------------------------------ what is not an error


def test_old_model_without_checksums_loads_with_a_warning(tiny_model, tmp_path, caplog):
    from hierface.hierarchy.model import HierarchicalModel

    old = tmp_path / "old"
    shutil.copytree(tiny_model, old)
    edit_manifest(old, lambda m: m.pop("checksums"))
    with caplog.at_level("WARNING"):
        model = HierarchicalModel.load(old)
        model.node_model("mouth")
    assert any("without checksums" in r.message for r in caplog.records)
    # ... but its range checks still refuse huge values
    huge_components(old / "nodes" / "mouth.npz")
    with pytest.raises(Exception, match="outside its valid range"):
        HierarchicalModel.load(old).node_model("mouth")


def test_intact_model_verifies(tiny_model):
    from hierface.hierarchy.model import HierarchicalModel

    model = HierarchicalModel.load(tiny_model)
    sums = model.manifest["checksums"]["files"]
    assert {"nodes/face.npz", "nodes/mouth.npz", "lut/mouth.keys.npz", "lut/mouth.values.npy",
            "speech/hmcm.npz", "speech/synth.json"} <= set(sums)
    assert all(model.verify_file(rel) for rel in sums)
    assert model.lut("mouth").n_rows == model.manifest["n_used"]


def test_sigterm_swallowed_by_a_library_still_exits_as_sigterm(monkeypatch, capsys):
    """A library that catches hierface's SIGTERM exception and raises a plain KeyboardInterrupt later
    (scikit-learn's perceptron fit, re-raised by the regressor) still ends the command with 143, not 130."""
    import argparse

    from hierface import cli

    def command(args):
        try:
            cli._raise_terminated(15, None)  # what the SIGTERM handler does
        except KeyboardInterrupt:
            pass  # the library swallows it ...
        raise KeyboardInterrupt("interrupted while fitting a perceptron")  # ... and the caller raises again

    parser = argparse.ArgumentParser()
    parser.set_defaults(func=command, verbose=0, quiet=True)
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    assert cli.main([]) == 143
    assert "interrupted" in capsys.readouterr().err

    def ctrl_c(args):
        raise KeyboardInterrupt

    parser.set_defaults(func=ctrl_c)
    assert cli.main([]) == 130  # the flag of the run before is cleared
