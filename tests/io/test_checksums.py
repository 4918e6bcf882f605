"""Per-array checksums and output-path checks of ``hierface.io.files`` on tiny hand-made files."""

from __future__ import annotations

import os
import zipfile

import numpy as np
import pytest

from hierface.errors import InputFileError
from hierface.io.files import (WHOLE_FILE, OutputPathError, check_output_dir, check_output_file, describe_error,
                               file_checksums, verify_checksums, write_npz)

ARRAYS = {"a": np.arange(12, dtype=np.float64).reshape(3, 4), "b": np.array([1, 2, 3], np.int64),
          "c": np.float32(2.5)}


def test_checksums_are_per_array_and_the_same_compressed_or_not(tmp_path):
    write_npz(tmp_path / "s.npz", ARRAYS, compress=False)
    write_npz(tmp_path / "z.npz", ARRAYS, compress=True)
    stored, zipped = file_checksums(tmp_path / "s.npz"), file_checksums(tmp_path / "z.npz")
    assert set(stored) == {"a", "b", "c"} and stored == zipped
    assert len({stored["a"], stored["b"], stored["c"]}) == 3 and all(len(h) == 16 for h in stored.values())
    write_npz(tmp_path / "s2.npz", {**ARRAYS, "a": ARRAYS["a"] + 1e-12}, compress=False)
    changed = file_checksums(tmp_path / "s2.npz")
    assert changed["a"] != stored["a"] and changed["b"] == stored["b"]


def test_checksums_read_the_files_and_never_map_them(tmp_path, monkeypatch):
    """A mapped file's pages count in the process's resident memory (a model's look-up tables grow with the
    corpus): checksums are computed from reads, with the same values as hashing the stored bytes at once."""
    import xxhash

    import hierface.io.files as files
    from hierface.io.files import read_npz

    big = np.arange(3 * files._BLOCK // 8 + 5, dtype=np.float64)  # more than two read blocks
    np.save(tmp_path / "v.npy", big)
    write_npz(tmp_path / "s.npz", {**ARRAYS, "big": big}, compress=False)
    (tmp_path / "raw.bin").write_bytes(b"xyz" * 1000)

    def no_map(*_a, **_k):
        raise AssertionError("checksums mapped a file")

    monkeypatch.setattr(files._mmap, "mmap", no_map)
    assert file_checksums(tmp_path / "v.npy") == {"values": xxhash.xxh3_64_hexdigest((tmp_path / "v.npy").read_bytes())}
    assert file_checksums(tmp_path / "raw.bin") == {WHOLE_FILE: xxhash.xxh3_64_hexdigest(b"xyz" * 1000)}
    got = file_checksums(tmp_path / "s.npz")
    with zipfile.ZipFile(tmp_path / "s.npz") as zf:
        assert got == {name[:-4]: xxhash.xxh3_64_hexdigest(zf.read(name)) for name in zf.namelist()}
    monkeypatch.undo()
    mapped: dict[str, str] = {}
    arrays = read_npz(tmp_path / "s.npz", mmap=True, checksums=mapped)  # arrays mapped, checksums read
    assert mapped == got
    np.testing.assert_array_equal(arrays["big"], big)


def test_a_flipped_byte_names_its_array(tmp_path):
    p = tmp_path / "s.npz"
    write_npz(p, ARRAYS, compress=False)
    want = file_checksums(p)
    verify_checksums(p, want)  # intact
    with zipfile.ZipFile(p) as zf:
        info = zf.getinfo("a.npy")
    raw = bytearray(p.read_bytes())
    raw[info.header_offset + 30 + len("a.npy") + 128 + 8] ^= 0x01  # inside a's data (after its 128-byte header)
    p.write_bytes(bytes(raw))
    got = file_checksums(p)
    assert got["a"] != want["a"] and got["b"] == want["b"]
    with pytest.raises(InputFileError, match=r"array 'a' does not match the checksum"):
        verify_checksums(p, want)
    with pytest.raises(InputFileError, match=r"array 'zz' is missing"):
        verify_checksums(p, {**got, "zz": "0" * 16})
    with pytest.raises(InputFileError, match=r"holds an array 'b' that was not written with it"):
        verify_checksums(p, {k: v for k, v in got.items() if k != "b"})


def test_npy_and_other_files(tmp_path):
    np.save(tmp_path / "v.npy", np.zeros((2, 3), np.uint8))
    (tmp_path / "m.json").write_text('{"x": 1}')
    assert set(file_checksums(tmp_path / "v.npy")) == {"values"}
    one = file_checksums(tmp_path / "m.json")
    assert set(one) == {WHOLE_FILE}
    (tmp_path / "m.json").write_text('{"x": 2}')
    with pytest.raises(InputFileError, match="the file does not match"):
        verify_checksums(tmp_path / "m.json", one)
    with pytest.raises(InputFileError, match="file is missing"):
        verify_checksums(tmp_path / "gone.npz", one)
    (tmp_path / "bad.npz").write_bytes(b"PK not a zip")
    with pytest.raises(InputFileError, match="not a readable array file"):
        verify_checksums(tmp_path / "bad.npz", one)


def test_output_file_checks(tmp_path, monkeypatch):
    (tmp_path / "d").mkdir()
    (tmp_path / "f.txt").write_text("x")
    assert check_output_file(tmp_path / "new" / "deeper" / "a.mp4") == tmp_path / "new" / "deeper" / "a.mp4"
    assert not (tmp_path / "new").exists()  # nothing is created
    check_output_file(tmp_path / "f.txt")  # an existing file is replaced atomically: fine
    with pytest.raises(OutputPathError, match=r"--out .*/d: is a folder"):
        check_output_file(tmp_path / "d")
    with pytest.raises(OutputPathError, match=r"f.txt is a file, not a folder"):
        check_output_file(tmp_path / "f.txt" / "a.mp4", option="--params-out")
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if str(p) == str(tmp_path / "d") else real_access(p, mode))
    with pytest.raises(OutputPathError, match="permission denied"):
        check_output_file(tmp_path / "d" / "a.mp4")


def test_output_dir_checks(tmp_path, monkeypatch):
    (tmp_path / "f.txt").write_text("x")
    (tmp_path / "d").mkdir()
    assert check_output_dir(tmp_path / "d") == tmp_path / "d"
    check_output_dir(tmp_path / "new" / "deeper")
    assert not (tmp_path / "new").exists()
    with pytest.raises(OutputPathError, match="is a file, not a folder"):
        check_output_dir(tmp_path / "f.txt")
    with pytest.raises(OutputPathError, match="f.txt is a file, not a folder"):
        check_output_dir(tmp_path / "f.txt" / "sub")
    monkeypatch.setattr(os, "access", lambda p, mode: False)
    with pytest.raises(OutputPathError, match="cannot write in this folder"):
        check_output_dir(tmp_path / "d")


def test_describe_error_is_one_printable_line():
    msg = describe_error(ValueError("bad\nheader \x00\x01 " + "x" * 300), limit=60)
    assert "\n" not in msg and "\x00" not in msg and len(msg) == 60 and msg.endswith("...")
