"""Tests of landmark file formats: iBUG .pts (1-based) and the landmark CSV."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from hierface.errors import InputFileError
from hierface.landmarks.formats import (
    read_landmark_csv,
    read_pts,
    read_seed_landmarks,
    write_landmark_csv,
    write_pts,
)


def _points(seed: int = 0) -> np.ndarray:
    return (np.random.default_rng(seed).random((68, 2)) * [360, 288]).astype(np.float32)


def _pts_text(points) -> str:
    body = "\n".join(f"{x} {y}" for x, y in points)
    return f"version: 1\nn_points: 68\n{{\n{body}\n}}\n"


def test_pts_roundtrip(tmp_path):
    pts = _points()
    write_pts(tmp_path / "a.pts", pts)
    back = read_pts(tmp_path / "a.pts")
    assert back.shape == (68, 2) and back.dtype == np.float32
    assert_allclose(back, pts, atol=1e-5)


def test_pts_is_one_based(tmp_path):
    pts = np.zeros((68, 2), np.float32)
    pts[3] = (10.0, 20.0)
    write_pts(tmp_path / "a.pts", pts)
    lines = (tmp_path / "a.pts").read_text().splitlines()
    assert lines[:3] == ["version: 1", "n_points: 68", "{"] and lines[-1] == "}"
    assert [float(v) for v in lines[3].split()] == [1.0, 1.0]  # pixel (0, 0) is written as (1, 1)
    assert [float(v) for v in lines[3 + 3].split()] == [11.0, 21.0]
    # a hand-written 300-W file: its (1, 1) is our top-left pixel centre (0, 0)
    (tmp_path / "b.pts").write_text(_pts_text([(1, 1)] + [(5.5, 2.25)] * 67))
    got = read_pts(tmp_path / "b.pts")
    assert_allclose(got[0], [0, 0])
    assert_allclose(got[1], [4.5, 1.25])


def test_pts_tolerates_blank_lines_and_crlf(tmp_path):
    text = _pts_text(_points() + 1).replace("\n", "\r\n").replace("{\r\n", "{\r\n\r\n")
    (tmp_path / "c.pts").write_bytes(text.encode())
    assert_allclose(read_pts(tmp_path / "c.pts"), _points(), atol=1e-3)


@pytest.mark.parametrize(
    "text, match",
    [
        (_pts_text([(1, 2)] * 67), "list holds 67"),
        ("version: 1\nn_points: 49\n{\n" + "1 2\n" * 49 + "}\n", "49 points"),
        ("version: 1\n{\n" + "1 2\n" * 68 + "}\n", "n_points"),
        ("version: 1\nn_points: 68\n{\n" + "1 2\n" * 10 + "1 x\n" + "1 2\n" * 57 + "}\n", "line 14.*'x'"),
        ("version: 1\nn_points: 68\n{\n" + "1 2\n" * 10 + "1 2 3\n" + "1 2\n" * 57 + "}\n", "line 14"),
        ("version: 1\nn_points: 68\n{\n" + "1 2\n" * 68, "not closed"),
        ("version: 1\nn_points: 68\n" + "1 2\n" * 68, "line 3"),
        ("version: 1\nn_points: 68\n{\n" + "1 2\n" * 68 + "}\nextra\n", "line 73"),
        ("version: 1\nn_points: 68\n{\n" + "1 2\n" * 67 + "nan 2\n}\n", "not finite"),
    ],
)
def test_bad_pts_files(tmp_path, text, match):
    path = tmp_path / "bad.pts"
    path.write_text(text)
    with pytest.raises(InputFileError, match=match) as info:
        read_pts(path)
    assert "bad.pts" in str(info.value)


def test_missing_pts(tmp_path):
    with pytest.raises(InputFileError, match="not found"):
        read_pts(tmp_path / "none.pts")


def test_csv_roundtrip_and_header(tmp_path):
    lms = {12: _points(1), 3: _points(2)}
    write_landmark_csv(tmp_path / "l.csv", lms)
    lines = (tmp_path / "l.csv").read_text().splitlines()
    assert lines[0].startswith("frame,x0,y0,x1,y1,") and lines[0].endswith(",x67,y67")
    assert len(lines[0].split(",")) == 137
    assert [ln.split(",")[0] for ln in lines[1:]] == ["3", "12"]
    assert float(lines[1].split(",")[1]) == pytest.approx(lms[3][0, 0], abs=1e-5)  # 0-based, no offset
    back = read_landmark_csv(tmp_path / "l.csv")
    assert list(back) == [3, 12]
    for f in lms:
        assert back[f].dtype == np.float32
        assert_allclose(back[f], lms[f], atol=1e-5)


def test_csv_write_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="shape"):
        write_landmark_csv(tmp_path / "x.csv", {0: np.zeros((5, 2))})
    with pytest.raises(ValueError, match="non-negative"):
        write_landmark_csv(tmp_path / "x.csv", {-1: _points()})
    assert not (tmp_path / "x.csv").exists()


def _csv(rows: list[str]) -> str:
    header = "frame," + ",".join(f"x{i},y{i}" for i in range(68))
    return "\n".join([header] + rows) + "\n"


ROW = ",".join(["1.5"] * 136)


@pytest.mark.parametrize(
    "text, match",
    [
        ("", "empty"),
        ("frame,x,y\n0,1,2\n", "line 1: bad header"),
        (_csv([f"0,{ROW}", f"1,{ROW},7"]), "line 3: 138 columns"),
        (_csv([f"a,{ROW}"]), "line 2: frame 'a'"),
        (_csv([f"-2,{ROW}"]), "line 2: frame index -2"),
        (_csv([f"4,{ROW}", f"4,{ROW}"]), "line 3: frame 4 appears twice"),
        (_csv([f"4,{ROW[:-3]}zz"]), "line 2: 'zz'"),
    ],
)
def test_bad_csv_files(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(InputFileError, match=match) as info:
        read_landmark_csv(path)
    assert "bad.csv" in str(info.value)


def test_csv_comments_and_blank_lines(tmp_path):
    path = tmp_path / "c.csv"
    path.write_text("# made by hand\n" + _csv(["", f"7,{ROW}"]))
    got = read_landmark_csv(path)
    assert list(got) == [7]
    assert_allclose(got[7], 1.5)


def test_seed_landmarks_from_csv_or_pts_dir(tmp_path):
    lms = {0: _points(3), 40: _points(4)}
    write_landmark_csv(tmp_path / "seeds.csv", lms)
    d = tmp_path / "seeds"
    for f, p in lms.items():
        write_pts(d / f"{f:06d}.pts", p)
    (d / "notes.txt").write_text("ignored")
    for src in (tmp_path / "seeds.csv", d):
        got = read_seed_landmarks(src)
        assert list(got) == [0, 40]
        assert_allclose(got[40], lms[40], atol=1e-5)


def test_seed_landmarks_errors(tmp_path):
    with pytest.raises(InputFileError, match="not found"):
        read_seed_landmarks(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputFileError, match="no .pts files"):
        read_seed_landmarks(tmp_path / "empty")
    d = tmp_path / "named"
    write_pts(d / "face.pts", _points())
    with pytest.raises(InputFileError, match="face.pts.*frame index"):
        read_seed_landmarks(d)
    d2 = tmp_path / "dup"
    write_pts(d2 / "12.pts", _points())
    write_pts(d2 / "0012.pts", _points())
    with pytest.raises(InputFileError, match="more than one"):
        read_seed_landmarks(d2)
