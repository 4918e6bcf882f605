"""`hierface mcgurk build | analyse` through the command's own parser (folder clips, --real-only)."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import soundfile as sf

from hierface.commands import mcgurk_cmd
from hierface.io.encode import VideoWriter
from hierface.mcgurk.server import ExperimentStore
from hierface.mcgurk.stimuli import load_manifest

from . import SMALL_TUPLES


def run(argv):
    p = argparse.ArgumentParser()
    p.add_argument("-q", "--quiet", action="store_true")
    sub = p.add_subparsers()
    mcgurk_cmd.register(sub)
    args = p.parse_args(["-q", *argv])
    return args.func(args)


@pytest.fixture()
def folder(tmp_path):
    d = tmp_path / "words"
    d.mkdir()
    fps, sr = 25, 16000
    t = np.arange(int(0.5 * sr)) / sr
    for i, w in enumerate(["vet", "dead", "dock", "die", "goat", "bat", "mat", "might", "boat"]):
        audio = np.where((t > 0.15) & (t < 0.35), 0.3 * np.sin(2 * np.pi * (200 + 40 * i) * t), 0).astype(np.float32)
        with VideoWriter(d / f"{w}.mp4", fps=fps, size=(32, 32), audio=audio, audio_rate=sr, preset="ultrafast") as vw:
            for k in range(int(0.5 * fps)):
                vw.write(np.full((32, 32, 3), (10 * k) % 255, np.uint8))
    sf.write(str(d / "mock.wav"), np.where((t > 0.1) & (t < 0.3), 0.3 * np.sin(2 * np.pi * 300 * t), 0), sr)
    return d


def test_build_real_only_from_folder_then_analyse(folder, tmp_path, capsys):
    tfile = tmp_path / "t.toml"
    tfile.write_text(SMALL_TUPLES)
    out = tmp_path / "stim"
    assert run(["mcgurk", "build", "--clips", str(folder), "--tuples", str(tfile), "--out", str(out), "--real-only",
                "--sizes", "32x32,64x64", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["n_stimuli"] == 6 and summary["n_examples"] == 2 and summary["types"] == ["real"]
    m = load_manifest(out)
    mock = next(e for e in m["stimuli"] if e["tuple_id"] == "mock-dock-knock")
    assert mock["audio_word"]["path"].endswith("mock.wav") and mock["video_word"]["path"].endswith("dock.mp4")
    # the wav's word (0.1-0.3 s) is lined up on the video's (0.15-0.35 s)
    assert abs(mock["audio_word"]["word_start_s"] - 0.1) < 0.011
    assert abs(mock["video_word"]["word_start_s"] - 0.15) < 0.011

    store = ExperimentStore(tmp_path / "db.sqlite", m)
    for k in range(3):
        pid = store.create_participant()
        st = store.state(pid)
        while st["phase"] in ("example", "trial"):
            st = store.answer(pid, {"phase": st["phase"], "position": st["position"],
                                    "response": "vat" if k else "bat"})
        store.answer_questions(pid, {"q1": "yes", "q2": "no", "q3": "no"})
    store.close()
    res_dir = tmp_path / "res"
    assert run(["mcgurk", "analyse", "--db", str(tmp_path / "db.sqlite"), "--tuples", str(tfile), "--out",
                str(res_dir)]) == 0
    text = capsys.readouterr().out
    assert "ANOVA not computed" in text  # one video type only
    res = json.loads((res_dir / "results.json").read_text())
    assert res["n_complete"] == 3 and res["types"] == ["real"]
    # "vat" is McGurk only for bat-vet-vat; for the other tuples it is an unlisted McGurk (Any) / Other
    per = {r["participant"]: r for r in res["per_participant"]}
    counts = sorted((r["any"]["mcgurk"], r["expected"]["mcgurk"], r["expected"]["other"]) for r in per.values())
    # "bat" is audio for bat-vet-vat only: for the other two tuples it is McGurk (Any) and Other (Expected)
    assert counts == [(4, 0, 4), (6, 2, 4), (6, 2, 4)]
    assert {"tuple_id": "mat-dead-gnat", "response": "vat", "count": 4} in res["unlisted"]["any"]
    assert res["questions"]["q1"]["yes"] == 3
    assert (res_dir / "report.md").read_text().startswith("# McGurk experiment results")


def test_cli_errors_are_hierface_errors(tmp_path):
    from hierface.errors import HierfaceError

    with pytest.raises(HierfaceError):
        run(["mcgurk", "build", "--tuples", str(tmp_path / "none.toml"), "--out", str(tmp_path / "o")])
    with pytest.raises(HierfaceError):
        run(["mcgurk", "analyse", "--db", str(tmp_path / "none.sqlite"), "--tuples", str(tmp_path / "x.toml"),
             "--out", str(tmp_path / "o")])
