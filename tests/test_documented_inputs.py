"""Every path a documented benchmark command reads is there on a fresh clone after ``make install``.

``test_documented_commands`` checks that each documented command is accepted by its script. A
command can still fail on a fresh clone because what it reads does not exist: a corpus no
documented command builds, a model under a name nothing writes, a file dropped from ``examples/``.
Here every input path of every documented benchmark command (and of the ``hierface`` commands
BENCHMARKS.md gives to build its corpora and models) must be one of

* a file or folder of the repository (``examples/keyframes.toml``, ``benchmarks/results/...``);
* in ``../shared/data`` (checked when that folder is there, skipped with a reason when it is not);
* written by another documented command: its ``--out``, ``--work``, ``--json``, ``--db`` or
  positional output (``bench_work/s1_train``, ``s1_dev`` and ``m2`` are what
  ``bench_visual_speech.py --work bench_work`` builds), a checkout made by a documented
  ``git worktree add``, or ``.venv/`` (``make install``).

Which argument is an input and which an output is read from the script's own argument parser
(its ``dest``), so a renamed option is followed without editing this file.
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.test_documented_commands import DOCS, ROOT, argv_of, parse_command

SHARED_DATA = "../shared/data"
# Parser dests whose value a command writes (files or folders), and a script's own besides them.
OUTPUT_DESTS = frozenset({"out", "work", "json", "figures"})
SCRIPT_OUTPUT_DESTS = {"mcgurk_simulate.py": frozenset({"db"})}  # `hierface mcgurk analyse --db` reads it
# Folders no command is taken to build as a whole: a script writing somewhere inside them says where.
SHARED_FOLDERS = frozenset({".", "..", "bench_work"})
# Scripts whose --work folder is the shared bench_work/: what each builds there (not all of it).
WORK_PRODUCTS = {
    "bench_visual_speech.py": ("s1_train", "s1_dev", "m2"),
    "run_all.py": ("s1_train", "s1_dev", "m2"),
    "bench_learning_curve.py": ("s1_extra",),
}
INLINE = re.compile(r"`((?:\.venv/bin/(?:python benchmarks/|hierface )|git worktree add |make -C )[^`]*)`")
FENCED = re.compile(r"^```[a-z]*\n(.*?)^```", re.S | re.M)
PLACEHOLDER = re.compile(r"^[A-Z][A-Z0-9_]*(\.[A-Za-z0-9]+)?$")  # MODEL, OTHER_CHECKOUT, SPEECH.wav


@dataclass
class Command:
    """One documented command line: what it reads and what it writes, as repository-relative paths."""

    text: str
    doc: str
    reads: list[str] = field(default_factory=list)
    writes: list[str] = field(default_factory=list)
    placeholders: list[str] = field(default_factory=list)
    unparsed: str | None = None  # why its arguments could not be classified


def command_lines(docs: list[Path]) -> list[tuple[str, str]]:
    """(command, doc name) for every command in inline code and in fenced blocks (``\\`` joins
    continued lines); ``a && b`` gives two commands."""
    found: dict[str, str] = {}
    for doc in docs:
        text = doc.read_text(encoding="utf-8")
        spans = [" ".join(s.split()) for s in INLINE.findall(text)]
        for block in FENCED.findall(text):
            joined = re.sub(r"\\\n\s*", " ", block)
            spans += [" ".join(line.split()) for line in joined.splitlines() if line.strip().startswith(".venv/bin/")]
        for span in spans:
            for part in span.split("&&"):
                found.setdefault(part.strip(), doc.name)
    return sorted((cmd, doc) for cmd, doc in found.items())


def normalise(path: str) -> str:
    """A path as written from the repository root: absolute ones inside it or beside it made
    relative, ``./`` and ``..`` folded."""
    if os.path.isabs(path):
        path = os.path.relpath(path, ROOT)
    return os.path.normpath(path).replace(os.sep, "/")


def path_of(word: str) -> str | None:
    """The path in an argument (``model2=bench_work/m2`` -> ``bench_work/m2``), or None."""
    if word.startswith("-") or "://" in word:
        return None
    if "=" in word and "/" not in word.split("=", 1)[0]:
        word = word.split("=", 1)[1]
    return normalise(word) if "/" in word else None


def _values(value) -> list[str]:
    items = value if isinstance(value, (list, tuple)) else [value]
    return [str(v) for v in items if isinstance(v, (str, os.PathLike))]


def _hierface_namespace(argv: list[str]) -> argparse.Namespace | str:
    from hierface.cli import build_parser

    try:
        return build_parser().parse_args(argv)
    except SystemExit as exc:
        return f"hierface exited {exc.code} while parsing"


def classify(text: str, doc: str) -> Command:
    """Split a documented command's paths into what it reads and what it writes."""
    cmd = Command(text, doc)
    words = shlex.split(text.replace("[", " ").replace("]", " "))
    if words[:3] == ["git", "worktree", "add"]:
        cmd.writes = [normalise(w) for w in words[3:] if not w.startswith("-")][:1]
        return cmd
    if words[:2] == ["make", "-C"]:
        cmd.writes = [normalise(words[2]) + "/.venv"]
        return cmd
    if words[0] == ".venv/bin/hierface":
        argv, script = words[1:], None
        namespace = _hierface_namespace(argv)
    else:
        argv = argv_of(text)[1:]
        script = Path(words[1]).name
        namespace = parse_command(text)
    if isinstance(namespace, str):
        cmd.unparsed = namespace
        return cmd
    output_dests = OUTPUT_DESTS | SCRIPT_OUTPUT_DESTS.get(script, frozenset())
    written: set[str] = set()
    for dest, value in vars(namespace).items():
        if dest not in output_dests:
            continue
        for v in _values(value):
            p = normalise(v)
            if dest == "work" and p == "bench_work":
                written.update(f"{p}/{name}" for name in WORK_PRODUCTS.get(script, ()))
            elif p not in SHARED_FOLDERS:
                written.add(p)
    cmd.writes = sorted(written)
    for word in (w for w in words[1:] if not w.startswith("-")):
        for piece in word.replace("=", "/").split("/"):
            if PLACEHOLDER.match(piece):
                cmd.placeholders.append(word)
                break
    for word in argv:
        p = path_of(word)
        if p is not None and p not in written and p not in cmd.reads and word not in cmd.placeholders:
            cmd.reads.append(p)
    for dest, value in vars(namespace).items():  # defaults that point into the repository or the data
        if dest in output_dests:
            continue
        for v in _values(value):
            p = path_of(v)
            if p and p not in cmd.reads and p not in written and (not p.startswith("../") or p.startswith(SHARED_DATA)):
                cmd.reads.append(p)
    return cmd


def _is_under(path: str, folder: str) -> bool:
    return path == folder or path.startswith(folder.rstrip("/") + "/")


def _static_part(path: str) -> str:
    """The part of a glob pattern before its first wildcard component."""
    parts = path.split("/")
    keep = [p for p in parts[: next((i for i, p in enumerate(parts) if any(c in p for c in "*?[")), len(parts))]]
    return "/".join(keep)


def missing_inputs(cmd: Command, everything: list[Command], root: Path = ROOT) -> tuple[list[str], list[str]]:
    """(why each unavailable input is, shared-data inputs not checked because the data is absent)."""
    problems = [f"{w}: a placeholder, not a path" for w in cmd.placeholders]
    if cmd.unparsed:
        return [*problems, cmd.unparsed], []
    unchecked: list[str] = []
    shared = (root / SHARED_DATA).resolve()
    produced = [w for other in everything if other is not cmd for w in other.writes]
    for path in cmd.reads:
        wild = any(c in path for c in "*?[")
        if _is_under(path, SHARED_DATA):
            if not shared.is_dir():
                unchecked.append(path)
            elif not (glob.glob(str(root / path)) if wild else (root / path).exists()):
                problems.append(f"{path}: not in {SHARED_DATA}")
            continue
        if _is_under(path, ".venv"):
            continue  # make install
        base = _static_part(path) if wild else path
        if any(_is_under(base, w) for w in produced):
            continue
        in_repo = not path.startswith("../") and not _is_under(path, "bench_work")
        if in_repo and (glob.glob(str(root / path)) if wild else (root / path).exists()):
            continue
        problems.append(f"{path}: neither in the repository nor written by a documented command")
    return problems, unchecked


def all_commands(docs: list[Path] = DOCS) -> list[Command]:
    return [classify(text, doc) for text, doc in command_lines(docs)]


@pytest.fixture(scope="module")
def documented() -> list[Command]:
    return all_commands()


def _checked(cmd: Command) -> bool:
    """Benchmark commands everywhere, and the hierface commands of BENCHMARKS.md (its recipes)."""
    return cmd.text.startswith(".venv/bin/python benchmarks/") or (
        cmd.doc == "BENCHMARKS.md" and cmd.text.startswith(".venv/bin/hierface "))


CHECKED = [(t, d) for t, d in command_lines(DOCS)
           if t.startswith(".venv/bin/python benchmarks/") or (d == "BENCHMARKS.md" and t.startswith(".venv/bin/hierface "))]


def test_the_docs_give_commands_that_read_paths(documented):
    reading = [c for c in documented if _checked(c) and c.reads]
    assert len(reading) >= 20, [c.text for c in documented]
    assert any(c.text.startswith(".venv/bin/hierface ") for c in reading)  # the recipes are seen


@pytest.mark.parametrize("text,doc", CHECKED, ids=[t[:90] for t, _ in CHECKED])
def test_documented_command_reads_only_what_a_fresh_clone_has(text, doc, documented):
    cmd = next(c for c in documented if c.text == text)
    problems, unchecked = missing_inputs(cmd, documented)
    assert not problems, f"{doc}: {text!r}: " + "; ".join(problems)
    if unchecked:
        pytest.skip(f"{SHARED_DATA} is absent here: not checked {', '.join(unchecked)}")


# --- the check itself, on made-up commands ------------------------------------------------------

BUILD = Command(".venv/bin/python benchmarks/bench_visual_speech.py --work bench_work", "made-up",
                writes=["bench_work/s1_train", "bench_work/s1_dev", "bench_work/m2"])


def test_a_path_nothing_builds_is_caught():
    cmd = classify(".venv/bin/python benchmarks/bench_train.py evaluate bench_work/s1_nothing bench_work/m2", "made-up")
    assert cmd.reads == ["bench_work/s1_nothing", "bench_work/m2"]
    problems, _ = missing_inputs(cmd, [BUILD, cmd])
    assert problems == ["bench_work/s1_nothing: neither in the repository nor written by a documented command"]


def test_a_path_another_command_writes_is_accepted_and_its_own_output_is_not_an_input():
    concat = classify(".venv/bin/python benchmarks/bench_scale.py concat bench_work/s1_train bench_work/s1_dev"
                      " --out bench_work/s1_both", "made-up")
    assert concat.writes == ["bench_work/s1_both"] and "bench_work/s1_both" not in concat.reads
    train = classify(".venv/bin/python benchmarks/bench_scale.py train bench_work/s1_both --json bench_work/t.json",
                     "made-up")
    assert missing_inputs(train, [BUILD, concat, train])[0] == []
    assert missing_inputs(train, [BUILD, train])[0]  # without the concat nothing builds it
    assert missing_inputs(concat, [concat])[0]  # nor is the command's own output an input it may rely on


def test_a_default_work_folder_in_bench_work_builds_only_what_its_script_is_known_to():
    voices = classify(".venv/bin/python benchmarks/bench_voices.py --model bench_work/m2", "made-up")
    assert not any(w.startswith("bench_work") for w in voices.writes)  # its default --work is bench_work
    stray = classify(".venv/bin/python benchmarks/bench_model_load.py --model bench_work/m7", "made-up")
    assert missing_inputs(stray, [BUILD, voices, stray])[0]
    analyse = classify(".venv/bin/hierface mcgurk analyse --db bench_work/mcg.sqlite"
                       " --tuples examples/mcgurk_grid_tuples.toml --out bench_work/mcg_results", "made-up")
    assert "bench_work/mcg.sqlite" in analyse.reads  # --db is read here, written by mcgurk_simulate.py
    assert missing_inputs(analyse, [BUILD, analyse])[0] == [
        "bench_work/mcg.sqlite: neither in the repository nor written by a documented command"]


def test_bench_work_is_not_taken_from_this_machine(tmp_path):
    (tmp_path / "bench_work" / "m9").mkdir(parents=True)  # a folder built here by hand
    cmd = classify(".venv/bin/python benchmarks/bench_model_load.py --model bench_work/m9", "made-up")
    assert missing_inputs(cmd, [BUILD, cmd], root=tmp_path)[0]


def test_files_of_the_repository_and_a_documented_worktree_count():
    cmd = classify(".venv/bin/python benchmarks/bench_animate.py --model bench_work/m2 --keyframes examples/keyframes.toml"
                   " --json benchmarks/results/x.json", "made-up")
    assert "examples/keyframes.toml" in cmd.reads and missing_inputs(cmd, [BUILD, cmd])[0] == []
    gone = classify(".venv/bin/python benchmarks/bench_animate.py --model bench_work/m2 --keyframes examples/gone.toml",
                    "made-up")
    assert missing_inputs(gone, [BUILD, gone])[0] == [
        "examples/gone.toml: neither in the repository nor written by a documented command"]
    before = classify(".venv/bin/python benchmarks/bench_speech_memory.py bench_work/m2 bench_work/s1_train"
                      " --src ../before/src --label a --label b", "made-up")
    assert missing_inputs(before, [BUILD, before])[0] == [
        "../before/src: neither in the repository nor written by a documented command"]
    worktree = classify("git worktree add ../before 67e3207", "made-up")
    assert worktree.writes == ["../before"] and missing_inputs(before, [BUILD, worktree, before])[0] == []


def test_a_placeholder_is_not_a_path():
    cmd = classify(".venv/bin/python benchmarks/bench_speech_memory.py MODEL9 bench_work/s1_train", "made-up")
    assert missing_inputs(cmd, [BUILD, cmd])[0] == ["MODEL9: a placeholder, not a path"]


def test_shared_data_is_skipped_when_absent_and_checked_when_there(tmp_path):
    cmd = classify(".venv/bin/python benchmarks/bench_animate.py --model bench_work/m2 --keyframes none"
                   " --speech ../shared/data/speech/none_such.wav", "made-up")
    root = tmp_path / "repo"
    root.mkdir()
    assert missing_inputs(cmd, [BUILD, cmd], root=root) == ([], ["../shared/data/speech/none_such.wav"])
    (tmp_path / "shared" / "data" / "speech").mkdir(parents=True)
    assert missing_inputs(cmd, [BUILD, cmd], root=root)[0] == [
        "../shared/data/speech/none_such.wav: not in ../shared/data"]


def test_commands_in_fenced_blocks_and_chains_are_read(tmp_path):
    doc = tmp_path / "DOC.md"
    doc.write_text("Run `git worktree add ../b abc && make -C ../b install`.\n\n```\n"
                   ".venv/bin/hierface mcgurk build --model bench_work/m2 \\\n    --out bench_work/stim\n```\n",
                   encoding="utf-8")
    assert command_lines([doc]) == [
        (".venv/bin/hierface mcgurk build --model bench_work/m2 --out bench_work/stim", "DOC.md"),
        ("git worktree add ../b abc", "DOC.md"), ("make -C ../b install", "DOC.md")]


RESULTS_FILE = re.compile(r"benchmarks/results/[A-Za-z0-9_.-]+\.(?:json|md|png)")


def missing_results_files(docs: list[Path], root: Path = ROOT) -> list[str]:
    """The ``benchmarks/results/...`` files the docs name that the repository does not have."""
    named = {(doc.name, m) for doc in docs for m in RESULTS_FILE.findall(doc.read_text(encoding="utf-8"))}
    return sorted(f"{doc}: {path}" for doc, path in named if not (root / path).is_file())


def test_every_results_file_the_docs_name_is_in_the_repository():
    assert missing_results_files(DOCS) == []


def test_a_results_file_that_is_not_there_is_caught(tmp_path):
    (tmp_path / "benchmarks" / "results").mkdir(parents=True)
    (tmp_path / "benchmarks" / "results" / "here.json").write_text("{}", encoding="utf-8")
    doc = tmp_path / "DOC.md"
    doc.write_text("See `benchmarks/results/here.json` and `benchmarks/results/gone.json`.\n", encoding="utf-8")
    assert missing_results_files([doc], root=tmp_path) == ["DOC.md: benchmarks/results/gone.json"]
