"""Every benchmark command that BENCHMARKS.md, the README and docs/ give is one its script accepts.

A figure is only worth as much as the command that reproduces it: a flag renamed in a script, a
sub-command dropped or a value of the wrong type leaves a command in the docs that fails on a fresh
clone. Each documented ``.venv/bin/python benchmarks/SCRIPT.py ...`` command is parsed by the
script's own argument parser (run as ``__main__`` with that argv; the run stops right after
``parse_args``, so nothing is measured), and no command points into one machine's folders.
"""

from __future__ import annotations

import argparse
import glob
import re
import runpy
import shlex
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "BENCHMARKS.md", ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
COMMAND = re.compile(r"`(\.venv/bin/python benchmarks/[A-Za-z0-9_]+\.py[^`]*)`")


def documented_commands() -> list[tuple[str, str]]:
    found: dict[str, str] = {}
    for doc in DOCS:
        for span in COMMAND.findall(doc.read_text(encoding="utf-8")):
            for cmd in span.split("&&"):  # `a && b`: two commands, each parsed by its own script
                cmd = cmd.strip()
                if cmd.startswith(".venv/bin/python benchmarks/"):
                    found.setdefault(cmd, doc.name)
    return sorted((cmd, doc) for cmd, doc in found.items())


def argv_of(command: str) -> list[str]:
    """The command's argv as a shell would give it: optional ``[...]`` parts kept, globs expanded
    from the repository root (a pattern that matches nothing is passed on as it stands)."""
    words = shlex.split(command.replace("[", " ").replace("]", " "))
    argv: list[str] = []
    for w in words[1:]:  # drop the interpreter
        if any(c in w for c in "*?"):
            matches = sorted(glob.glob(str(ROOT / w)))
            argv.extend(matches or [w])
        else:
            argv.append(w)
    return argv


class ParsedOK(Exception):
    """Raised right after a script's parse_args succeeded: the command is accepted."""


COMMANDS = documented_commands()


def test_the_docs_give_benchmark_commands():
    assert len(COMMANDS) >= 20, COMMANDS  # the pattern still finds them


def parse_command(command: str) -> argparse.Namespace | str:
    """The namespace ``command``'s script makes of its arguments, or why it refuses them."""
    argv = argv_of(command)
    script = ROOT / argv[0]
    if not script.is_file():
        return f"{argv[0]} does not exist"
    if re.search(r"(^|\s)/(tmp|work|root|home)/", command):
        return "a machine path in the command"
    original = argparse.ArgumentParser.parse_args
    parsed: list[argparse.Namespace] = []

    def parse_then_stop(self, args=None, namespace=None):
        parsed.append(original(self, args, namespace))
        raise ParsedOK

    with pytest.MonkeyPatch.context() as m:
        m.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
        m.setattr(sys, "argv", [str(script), *argv[1:]])
        m.syspath_prepend(str(script.parent))
        m.chdir(ROOT)
        try:
            runpy.run_path(str(script), run_name="__main__")
        except ParsedOK:
            return parsed[0]
        except SystemExit as exc:
            return f"{script.name} exited {exc.code} while parsing"
    return f"{script.name} ran to the end without parsing its arguments"


def refusal(command: str, monkeypatch=None) -> str | None:
    """None when ``command``'s script accepts its arguments, else why not."""
    result = parse_command(command)
    return result if isinstance(result, str) else None


@pytest.mark.parametrize("command,doc", COMMANDS, ids=[c[:90] for c, _ in COMMANDS])
def test_documented_command_is_accepted_by_its_script(command, doc, monkeypatch, capsys):
    why = refusal(command, monkeypatch)
    assert why is None, f"{doc}: {command!r}: {why}: {capsys.readouterr().err.strip()}"


@pytest.mark.parametrize("command", [
    ".venv/bin/python benchmarks/bench_mfcc.py --no-such-flag 1",
    ".venv/bin/python benchmarks/bench_scale.py no-such-subcommand bench_work/s1_train",
    ".venv/bin/python benchmarks/bench_live.py --model bench_work/m2 --seconds ten",
    ".venv/bin/python benchmarks/bench_nothing.py",
    ".venv/bin/python benchmarks/bench_mfcc.py --json /tmp/mfcc.json",
])
def test_a_stale_command_is_caught(command, monkeypatch, capsys):
    assert refusal(command, monkeypatch) is not None
