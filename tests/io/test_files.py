"""Array files: read_npz, plain and memory-mapped."""

from __future__ import annotations

import numpy as np
import pytest

from hierface.errors import InputFileError
from hierface.io.files import read_npz, write_npz


def _arrays():
    rng = np.random.default_rng(0)
    return {
        "pca.components": rng.standard_normal((7, 33)),
        "f32": rng.standard_normal(5).astype(np.float32),
        "fortran": np.asfortranarray(rng.standard_normal((4, 6))),
        "ints": np.arange(12, dtype=np.int64).reshape(3, 4),
        "empty": np.zeros((0, 3)),
        "scalar": np.array(2.5),
        "big_endian": np.arange(4, dtype=">f8"),
    }


@pytest.mark.parametrize("compress", [False, True])
def test_mapped_read_equals_the_plain_read(tmp_path, compress):
    path = tmp_path / "a.npz"
    arrays = _arrays()
    write_npz(path, arrays, compress=compress)
    plain = read_npz(path)
    mapped = read_npz(path, mmap=True)
    assert set(mapped) == set(arrays)
    for k, want in arrays.items():
        got = mapped[k]
        assert got.dtype == want.dtype and got.shape == want.shape, k
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(plain[k], want)
    assert mapped["fortran"].flags.f_contiguous
    # copy-on-write: an array can be changed in memory, the file keeps its data
    mapped["pca.components"][0, 0] = 1e9
    assert read_npz(path)["pca.components"][0, 0] == arrays["pca.components"][0, 0]


def test_mapped_read_reports_bad_files(tmp_path):
    missing = tmp_path / "missing.npz"
    with pytest.raises(InputFileError, match="not found"):
        read_npz(missing, mmap=True)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file at all")
    with pytest.raises(InputFileError, match="not a readable"):
        read_npz(junk, mmap=True)
    # a stored member cut short: the header describes more bytes than the file holds
    path = tmp_path / "cut.npz"
    write_npz(path, {"x": np.arange(1000.0)}, compress=False)
    data = bytearray(path.read_bytes())
    import zipfile

    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("x.npy")
    # shrink the stored size in the central directory so it disagrees with the .npy header
    central = data.rfind(b"PK\x01\x02")
    data[central + 20:central + 24] = (info.compress_size - 8).to_bytes(4, "little")
    data[central + 24:central + 28] = (info.file_size - 8).to_bytes(4, "little")
    path.write_bytes(bytes(data))
    with pytest.raises(InputFileError, match="bytes stored"):
        read_npz(path, mmap=True)


def test_mapped_read_falls_back_to_reading(tmp_path, monkeypatch):
    import mmap

    path = tmp_path / "a.npz"
    write_npz(path, {"x": np.arange(6.0)}, compress=False)

    def refuse(*args, **kwargs):
        raise OSError(19, "No such device")  # what mmap raises on a file system that cannot map

    monkeypatch.setattr(mmap, "mmap", refuse)
    np.testing.assert_array_equal(read_npz(path, mmap=True)["x"], np.arange(6.0))


def test_write_npz_streams_row_blocks(tmp_path):
    from hierface.io.files import RowBlocks

    X = np.arange(42, dtype=np.float32).reshape(14, 3)
    blocks = RowBlocks((14, 3), np.float32, lambda: (X[i:i + 4] for i in range(0, 14, 4)))
    write_npz(tmp_path / "a.npz", {"keys": blocks, "frames": np.arange(14)}, compress=False)
    for mmap in (False, True):
        got = read_npz(tmp_path / "a.npz", mmap=mmap)
        np.testing.assert_array_equal(got["keys"], X)
        np.testing.assert_array_equal(got["frames"], np.arange(14))
    short = RowBlocks((15, 3), np.float32, lambda: iter([X]))
    with pytest.raises(ValueError, match="14 rows"):
        write_npz(tmp_path / "b.npz", {"keys": short}, compress=False)
    assert not (tmp_path / "b.npz").exists()  # nothing left behind
    with pytest.raises(ValueError, match="compress=False"):
        write_npz(tmp_path / "c.npz", {"keys": blocks})
