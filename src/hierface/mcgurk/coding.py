"""Coding free-text responses under the two schemes of thesis Sec. 12.4.

* **Any Audio - Any McGurk** (Table 12.2): a response in the tuple's accepted-audio list is
  ``"audio"``; *every* other response is ``"mcgurk"`` (the thesis: "all others were coded as
  McGurk"). Responses in neither accepted list are flagged ``listed=False`` so the analyst can
  review them and extend the tuple file.
* **Expected Audio - Expected McGurk - Other** (Table 12.3): ``"audio"`` if in the expected-audio
  list, ``"mcgurk"`` if in the expected-McGurk list, otherwise ``"other"``.

A blank response (nothing left after :func:`~hierface.mcgurk.tuples.normalise_response`) is coded
``"blank"`` under both schemes and left out of the counts.
"""

from __future__ import annotations

from dataclasses import dataclass

from hierface.mcgurk.tuples import McGurkTuple, normalise_response

ANY = "any"
EXPECTED = "expected"
SCHEMES = (ANY, EXPECTED)
SCHEME_TITLES = {ANY: "Any Audio - Any McGurk", EXPECTED: "Expected Audio - Expected McGurk - Other"}
CATEGORIES = {ANY: ("mcgurk", "audio"), EXPECTED: ("mcgurk", "audio", "other")}


@dataclass(frozen=True)
class Code:
    """The code of one response under one scheme."""

    category: str  # "audio", "mcgurk", "other" or "blank"
    listed: bool  # the normalised response appears in one of the scheme's lists


def code_any(t: McGurkTuple, response: str) -> Code:
    """Code ``response`` to tuple ``t`` under *Any Audio - Any McGurk*."""
    r = normalise_response(response)
    if not r:
        return Code("blank", False)
    if r in t.any_audio:
        return Code("audio", True)
    return Code("mcgurk", r in t.any_mcgurk)


def code_expected(t: McGurkTuple, response: str) -> Code:
    """Code ``response`` to tuple ``t`` under *Expected Audio - Expected McGurk - Other*."""
    r = normalise_response(response)
    if not r:
        return Code("blank", False)
    if r in t.expected_audio:
        return Code("audio", True)
    if r in t.expected_mcgurk:
        return Code("mcgurk", True)
    return Code("other", r in t.expected_other)


def code_response(t: McGurkTuple, response: str, *, scheme: str) -> Code:
    """Code ``response`` under ``scheme`` (``"any"`` or ``"expected"``)."""
    if scheme == ANY:
        return code_any(t, response)
    if scheme == EXPECTED:
        return code_expected(t, response)
    raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
