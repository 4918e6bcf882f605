from __future__ import annotations

import pytest

from hierface.corpus.alignment import AlignedWord, check_fits, parse_align, transcript
from hierface.errors import AlignmentError


def write(tmp_path, text, name="x.align"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_parse_grid_alignment(tmp_path):
    p = write(tmp_path, "0 23750 sil\n23750 29500 bin\n29500 34000 blue\n34000 35500 sp\n35500 74500 sil\n")
    words = parse_align(p)
    assert [w.word for w in words] == ["sil", "bin", "blue", "sp", "sil"]
    assert words[1].start_s == pytest.approx(0.95) and words[1].end_s == pytest.approx(1.18)
    assert transcript(words) == "bin blue"
    # start // 1000 is the 25 fps frame index
    assert words[1].frame_range(25) == (23, 30)
    assert AlignedWord("a", 0.0, 0.04).frame_range(25) == (0, 1)


def test_real_grid_alignment(grid_train):
    words = parse_align(grid_train / "bbaf2n.align")
    assert transcript(words) == "bin blue at f two now"
    check_fits(words, duration_s=3.0, path="bbaf2n.align")


@pytest.mark.parametrize("text,match", [
    ("0 100\n", "expected 'start end word'"),
    ("a b sil\n", "integers"),
    ("100 50 sil\n", "bad time range"),
    ("0 100 sil\n50 200 bin\n", "before the previous entry ends"),
    ("\n\n", "no alignment lines"),
])
def test_bad_alignment_files_name_the_line(tmp_path, text, match):
    with pytest.raises(AlignmentError, match=match):
        parse_align(write(tmp_path, text))


def test_alignment_longer_than_clip_is_refused(tmp_path):
    words = parse_align(write(tmp_path, "0 25000 sil\n25000 150000 bin\n"))
    with pytest.raises(AlignmentError, match="another clip"):
        check_fits(words, duration_s=3.0, path="x.align")
