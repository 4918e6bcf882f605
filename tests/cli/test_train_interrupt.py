"""SIGINT and SIGTERM at random moments during ``hierface train``: one line, no process left, a clean resume.

``train`` is started as a child process in its own process group on the
synthetic speaker's corpus with the tiny model's settings, interrupted by
SIGINT at a random moment, rerun and interrupted by SIGTERM at another, then
rerun to the end. Moments count from when ``hierface.cli.main`` has installed
its SIGTERM handler (before that, Python is still starting up and its own
default handling applies). The result must equal the same command run without
interruption: the same arrays (their recorded checksums, and ``params.npz``
array by array).
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from tests.cli.conftest import TINY_TRAIN


def _start(corpus: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "hierface.cli", "-q", "train", str(corpus), "--out", str(out),
                             *TINY_TRAIN], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env={**os.environ, "OMP_NUM_THREADS": "1"})


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def _catches_sigterm(pid: int) -> bool:
    """Whether process ``pid`` has installed a SIGTERM handler (Linux: the SigCgt mask in /proc/PID/status)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    mask = next((int(line.split()[1], 16) for line in status.splitlines() if line.startswith("SigCgt:")), 0)
    return bool(mask & (1 << (signal.SIGTERM - 1)))


def _wait_until_started(proc: subprocess.Popen, *, timeout: float = 60) -> None:
    """Until ``hierface.cli.main`` runs: before that Python itself is starting and its default handling applies."""
    deadline = time.monotonic() + timeout
    while not _catches_sigterm(proc.pid) and proc.poll() is None:
        assert time.monotonic() < deadline, "hierface did not start"
        time.sleep(0.02)


def _interrupt(corpus: Path, out: Path, sig: int, after_s: float) -> tuple[int, str]:
    proc = _start(corpus, out)
    _wait_until_started(proc)
    time.sleep(after_s)
    if proc.poll() is None:
        os.killpg(proc.pid, sig)
    _, err = proc.communicate(timeout=120)
    deadline = time.monotonic() + 10
    while _group_alive(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _group_alive(proc.pid), f"processes of the interrupted train are still running after {sig!r}"
    return proc.returncode, err


def _arrays(model: Path) -> dict:
    m = json.loads((model / "manifest.json").read_text())
    sums = {k: v for k, v in m["checksums"]["files"].items() if not k.endswith(".json")}
    params = {f.name: np.load(f) for f in sorted((model / "params").glob("*.npy"))}  # format 2: one file per array
    assert params, f"{model} has no per-frame parameter files"
    return {"checksums": sums, "params": params, "speech": m["stages"]["speech"]["n_states"]}


def test_interrupted_train_resumes_to_the_same_model(synthetic_corpus, tmp_path):
    corpus = Path(synthetic_corpus.root)
    rng = random.Random()
    seed = rng.randrange(10**6)
    rng.seed(seed)
    t0 = time.monotonic()
    ref = _start(corpus, tmp_path / "reference")  # uninterrupted; its time picks the moments to interrupt
    assert ref.communicate(timeout=600) and ref.returncode == 0
    full = time.monotonic() - t0
    out = tmp_path / "model"
    for sig in (signal.SIGINT, signal.SIGTERM):
        at = rng.uniform(0.0, 0.9 * full)  # counted from when main() runs
        code, err = _interrupt(corpus, out, sig, at)
        where = f"{signal.Signals(sig).name} at {at:.1f} s of {full:.1f} s (seed {seed})"
        assert "Traceback" not in err, f"{where}:\n{err}"
        # 0 or killed by the signal itself (-2, -15): main() had already finished (its handler is removed on
        # return) and the process was exiting; the final run below still has to give the same model
        if code not in (0, -signal.SIGINT, -signal.SIGTERM):
            assert code in (130, 143), f"{where}: exit {code}\n{err}"
            assert err.strip().splitlines()[-1] == "hierface: interrupted; finished work has been kept", where
    final = _start(corpus, out)
    _, err = final.communicate(timeout=600)
    assert final.returncode == 0, err
    got, want = _arrays(out), _arrays(tmp_path / "reference")
    assert got["checksums"] == want["checksums"] and got["speech"] == want["speech"]
    assert got["params"].keys() == want["params"].keys()
    for k in want["params"]:
        np.testing.assert_array_equal(got["params"][k], want["params"][k], err_msg=k)
    assert not [p for p in out.rglob(".*")], "temporary files were left behind"


def test_train_retrains_a_damaged_speech_stage(tiny_model, synthetic_corpus, tmp_path, capsys):
    """A speech stage whose files no longer match their checksums is retrained, not called "up to date"."""
    import shutil

    from hierface.cli import main
    from hierface.hierarchy.model import HierarchicalModel

    model = tmp_path / "model"
    shutil.copytree(tiny_model, model)
    hmcm = model / "speech" / "hmcm.npz"
    raw = bytearray(hmcm.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    hmcm.write_bytes(bytes(raw))
    assert main(["train", str(synthetic_corpus.root), "--out", str(model), *TINY_TRAIN]) == 0
    out = capsys.readouterr().out
    assert "hierarchy up to date" in out and "retraining them" in out and "speech synthesisers up to date" not in out
    assert HierarchicalModel.load(model).stage_intact("speech")
    want = json.loads((tiny_model / "manifest.json").read_text())["checksums"]["files"]["speech/hmcm.npz"]
    assert json.loads((model / "manifest.json").read_text())["checksums"]["files"]["speech/hmcm.npz"] == want
