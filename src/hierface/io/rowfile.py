"""Writing a large ``.npy`` array block by block, without holding or memory-mapping it.

Training writes per-frame arrays (parameters, look-up table rows) whose size grows with the
corpus. :class:`NpyRowWriter` creates the file at its final size (header plus a sparse body)
under a temporary name, writes row blocks at their offsets with ordinary file writes (so the
pages do not count against the writing process the way a writable memory map's dirty pages
do), and renames the file into place on :meth:`NpyRowWriter.close`. Several processes may write
disjoint row ranges of the same file (a cluster's encoding tasks). Readers open the result
with ``np.load(path, mmap_mode="r")``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["NpyRowWriter", "npy_data_offset"]


def npy_data_offset(path: str | os.PathLike) -> tuple[int, tuple[int, ...], np.dtype]:
    """Byte offset of the data, shape and dtype of an ``.npy`` file (reads the header only)."""
    with open(path, "rb") as fh:
        version = np.lib.format.read_magic(fh)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read(fh)
        if fortran:
            raise ValueError(f"{path}: Fortran-ordered arrays are not supported")
        return fh.tell(), tuple(shape), np.dtype(dtype)


class NpyRowWriter:
    """A C-ordered ``.npy`` file of ``shape`` and ``dtype``, filled by row blocks.

    Parameters
    ----------
    path : final file name; the data go to ``.NAME.part.npy`` beside it until :meth:`close`.
    shape, dtype : of the whole array (rows first).
    fill : optional value written to every row first (e.g. NaN for rows nobody writes).
    create : ``False`` to open a temporary file another process created (cluster workers).
    """

    def __init__(self, path: str | os.PathLike, shape: tuple[int, ...], dtype, *, fill: float | None = None,
                 create: bool = True) -> None:
        self.path = Path(path)
        self.tmp = self.path.with_name(f".{self.path.name}.part.npy")
        self.shape = tuple(int(s) for s in shape)
        self.dtype = np.dtype(dtype)
        self.row_bytes = int(np.prod(self.shape[1:], dtype=np.int64)) * self.dtype.itemsize
        if create:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.tmp, "wb") as fh:
                header = {"descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False,
                          "shape": self.shape}
                np.lib.format.write_array_header_2_0(fh, header)
                fh.truncate(fh.tell() + self.row_bytes * self.shape[0])
        self.offset, got_shape, got_dtype = npy_data_offset(self.tmp)
        if got_shape != self.shape or got_dtype != self.dtype:
            raise ValueError(f"{self.tmp}: holds {got_shape} {got_dtype}, expected {self.shape} {self.dtype}")
        self._fh = open(self.tmp, "r+b")
        if fill is not None and create:
            self.fill(fill)

    def fill(self, value: float, *, block_rows: int = 4096) -> None:
        """Write ``value`` into every row."""
        block = np.full((min(block_rows, max(1, self.shape[0])),) + self.shape[1:], value, dtype=self.dtype)
        for start in range(0, self.shape[0], block.shape[0]):
            self.write_rows(start, block[: self.shape[0] - start])

    def write_rows(self, start: int, block: np.ndarray) -> None:
        """Write ``block`` (rows of the array's row shape) at row ``start``."""
        block = np.ascontiguousarray(block, dtype=self.dtype)
        if block.shape[1:] != self.shape[1:] or not 0 <= start <= self.shape[0] - block.shape[0]:
            raise ValueError(f"rows {start}..{start + block.shape[0]} of shape {block.shape[1:]} do not fit "
                             f"an array of shape {self.shape}")
        self._fh.seek(self.offset + start * self.row_bytes)
        self._fh.write(block.tobytes())

    def write_row_indices(self, rows: np.ndarray, block: np.ndarray) -> None:
        """Write ``block[j]`` at row ``rows[j]`` (ascending rows; runs of consecutive rows are written at once)."""
        rows = np.asarray(rows, dtype=np.int64)
        if rows.size == 0:
            return
        breaks = np.flatnonzero(np.diff(rows) != 1) + 1
        for a, b in zip(np.r_[0, breaks], np.r_[breaks, rows.size]):
            self.write_rows(int(rows[a]), block[a:b])

    def flush(self) -> None:
        """Push buffered rows to the file (so that another handle reads them)."""
        self._fh.flush()

    def detach(self) -> None:
        """Close this handle without finishing the file (another writer will close it)."""
        self._fh.close()

    def close(self) -> Path:
        """Flush, and rename the finished file into place."""
        self._fh.close()
        os.replace(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Close and delete the unfinished file."""
        self._fh.close()
        self.tmp.unlink(missing_ok=True)
