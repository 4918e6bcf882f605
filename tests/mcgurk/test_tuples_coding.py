"""Tuple files (Sec. 12.2, Tables 12.1-12.3) and the two coding schemes (Sec. 12.4)."""

from __future__ import annotations

from pathlib import Path

import pytest

from hierface.errors import SpecError
from hierface.mcgurk.coding import code_response
from hierface.mcgurk.tuples import load_tuples, normalise_response, parse_tuples

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def test_thesis_tuples_transcribe_table_12_1():
    ts = load_tuples(EXAMPLES / "mcgurk_thesis_tuples.toml")
    assert [t.label for t in ts.tuples] == [
        "bat-vet-vat", "bent-vest-vent", "bet-vat-vet", "boat-vow-vote", "fame-face-feign", "mail-deal-nail",
        "mat-dead-gnat", "met-gal-net", "mock-dock-knock", "beige-gaze-daige"]
    assert [(e.audio, e.video, e.mcgurk) for e in ts.examples] == [("might", "die", "night"),
                                                                  ("boat", "goat", "dote")]
    by = ts.by_id()
    assert by["boat-vow-vote"].any_audio == ("boat", "bolt", "bought", "but", "boot", "booked", "port")
    assert len(by["boat-vow-vote"].any_mcgurk) == 11 and "vought" in by["boat-vow-vote"].any_mcgurk
    assert by["mail-deal-nail"].any_audio[0] == "mail"  # the audio word is always accepted
    assert by["fame-face-feign"].expected_other == ("fin", "fiend", "thin")
    assert len(by["beige-gaze-daige"].any_mcgurk) == 17


def test_grid_tuples_use_words_grid_says():
    ts = load_tuples(EXAMPLES / "mcgurk_grid_tuples.toml")
    grid_letters = set("abcdefghijklmnopqrstuvxyz")
    grid_words = grid_letters | {"bin", "lay", "place", "set", "blue", "green", "red", "white", "at", "by", "in",
                                 "with", "zero", "one", "two", "three", "four", "five", "six", "seven", "eight",
                                 "nine", "again", "now", "please", "soon"}
    for t in ts.tuples + ts.examples:
        assert t.audio in grid_words and t.video in grid_words, t.id
    assert ts.by_id()["b-g-d"].mcgurk == "d"


@pytest.mark.parametrize("tid, response, any_code, expected_code", [
    ("bent-vest-vent", "fent", ("mcgurk", True), ("mcgurk", True)),  # the thesis's own example
    ("bent-vest-vent", " Bint ", ("audio", True), ("audio", True)),
    ("boat-vow-vote", "Bolt", ("audio", True), ("other", True)),
    ("boat-vow-vote", "vought", ("mcgurk", True), ("other", False)),  # only in Table 12.2
    ("boat-vow-vote", "xylophone", ("mcgurk", False), ("other", False)),  # "all others were coded McGurk"
    ("mail-deal-nail", "MAIL.", ("audio", True), ("audio", True)),
    ("mail-deal-nail", "meal", ("audio", True), ("other", True)),
    ("mock-dock-knock", "Knock!", ("mcgurk", True), ("mcgurk", True)),
    ("mock-dock-knock", "hock", ("mcgurk", True), ("other", True)),
    ("beige-gaze-daige", "peege", ("audio", True), ("other", True)),
    ("mat-dead-gnat", "   ", ("blank", False), ("blank", False)),
])
def test_coding_schemes(tid, response, any_code, expected_code):
    t = load_tuples(EXAMPLES / "mcgurk_thesis_tuples.toml").by_id()[tid]
    a = code_response(t, response, scheme="any")
    e = code_response(t, response, scheme="expected")
    assert (a.category, a.listed) == any_code
    assert (e.category, e.listed) == expected_code


def test_normalise_response():
    assert normalise_response("  Vat! ") == "vat"
    assert normalise_response("B.") == "b"
    assert normalise_response("don\u2019t  know") == "don't know"
    assert normalise_response("<b>x</b>") == "b x b"


BASE = 'format = "hierface-mcgurk-tuples"\nversion = 1\n'


@pytest.mark.parametrize("body, message", [
    ("", "no [[tuple]] entries"),
    ('\n[[tuple]]\naudio = "bat"\nvideo = "vet"\n', "t.toml:4: tuple 1: missing mcgurk"),
    ('\n[[tuple]]\naudio = "bat"\nvideo = "vet"\nmcgurk = "vat"\n\n[[tuple]]\naudio = "bat"\nvideo = "vet"\n'
     'mcgurk = "vat"\n', "t.toml:9: duplicate id 'bat-vet-vat' (first at line 4)"),
    ('\n[[tuple]]\naudio = "bat"\nvideo = "bat"\nmcgurk = "vat"\n', "audio and video words are the same"),
    ('\n[[tuple]]\naudio = "bat"\nvideo = "vet"\nmcgurk = "vat"\ncolour = 1\n', "unknown key(s) colour"),
    ('\n[[tuple]]\naudio = "bat"\nvideo = "vet"\nmcgurk = "vat"\n[tuple.any]\naudio = "bat"\n',
     "'any.audio' must be a list"),
    ('\n[[tuple]]\naudio = "bat"\nvideo = "vet"\nmcgurk = "vat"\n[tuple.any]\naudio = ["vat"]\n',
     "vat accepted both as audio and as McGurk"),
    ('\n[[tuple]]\naudio = 3\nvideo = "vet"\nmcgurk = "vat"\n', "'audio' must be a non-empty word"),
    ('\n[[tuple]\naudio = "bat"\n', "not valid TOML"),
])
def test_validation_errors_say_where(body, message):
    with pytest.raises(SpecError) as exc:
        parse_tuples(BASE + body, path="t.toml")
    assert message in str(exc.value)
    assert str(exc.value).startswith("t.toml")


def test_wrong_format_and_missing_file(tmp_path):
    with pytest.raises(SpecError, match="format"):
        parse_tuples('format = "x"\nversion = 1\n')
    with pytest.raises(SpecError, match="not found"):
        load_tuples(tmp_path / "nope.toml")
