"""Safe file formats: atomic writes, JSON manifests and pickle-free ``.npz``.

A corpus or a model is a directory holding a JSON manifest and ``.npz``
arrays. Every write goes to a temporary file in the same directory and is
renamed into place, so a crash never leaves a half-written file behind.
Arrays are always loaded with ``allow_pickle=False``: a file from a stranger
cannot run code.
"""

from __future__ import annotations

import hashlib
import json
import mmap as _mmap
import os
import tempfile
import zipfile
from collections.abc import Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from hierface.errors import InputFileError


@contextmanager
def atomic_path(path: str | os.PathLike, *, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    The temporary file keeps ``path``'s suffix (or ``suffix``) so that libraries
    which pick a format from the file name still work.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix=".tmp" + (suffix if suffix is not None else path.suffix), dir=path.parent
    )
    os.close(fd)
    tmp_path = Path(tmp)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp makes 0600 files; give the normal permissions
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_json(path: str | os.PathLike, data: Any) -> None:
    """Write ``data`` as indented UTF-8 JSON, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n", encoding="utf-8")


def read_json(path: str | os.PathLike) -> Any:
    """Read a JSON file, raising :class:`InputFileError` with the path on any problem."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputFileError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputFileError(f"{path}: not a readable JSON file ({exc})") from None


def read_text(path: str | os.PathLike, *, what: str = "file", error: type[Exception] = InputFileError,
              hint: str = "") -> str:
    """Read a UTF-8 text file; a missing or unreadable file raises ``error`` naming it.

    ``what`` names the kind of file in the message ("alignment file", ...);
    ``hint`` is appended to the not-found message (e.g. where to find an example).
    """
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{path}: {what} not found{'; ' + hint if hint else ''}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read the {what} as text ({exc})") from None


def write_npz(path: str | os.PathLike, arrays: Mapping[str, np.ndarray], *, compress: bool = True) -> None:
    """Write named arrays to ``path`` (``.npz``) atomically. Object arrays are refused."""
    for name, arr in arrays.items():
        if np.asarray(arr).dtype == object:
            raise TypeError(f"array {name!r} has dtype object, which would need pickle")
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as fh:
            (np.savez_compressed if compress else np.savez)(fh, **{k: np.asarray(v) for k, v in arrays.items()})


def read_npz(path: str | os.PathLike, *, mmap: bool = False) -> dict[str, np.ndarray]:
    """Load every array of an ``.npz`` file, never unpickling.

    With ``mmap``, members stored uncompressed (``write_npz(..., compress=False)``) are
    memory-mapped copy-on-write instead of read: nothing is copied and pages are read when
    first touched (a model's large PCA bases, of which a renderer uses a part). The zip's CRC
    is then not checked (the ``.npy`` headers and the array sizes are); compressed members are
    read as usual.
    """
    path = Path(path)
    try:
        if mmap:
            try:
                return _read_npz_mapped(path)
            except OSError as exc:  # e.g. a file system that cannot map files: read it instead
                if isinstance(exc, FileNotFoundError):
                    raise
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise InputFileError(f"{path}: file not found") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise InputFileError(f"{path}: not a readable .npz array file ({exc})") from None


def _read_npz_mapped(path: Path) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    mapped = None  # one copy-on-write map of the whole file (one file descriptor), shared by its arrays
    with zipfile.ZipFile(path) as zf, open(path, "rb") as fh:
        for info in zf.infolist():
            if not info.filename.endswith(".npy"):
                continue
            name = info.filename[:-4]
            if info.compress_type != zipfile.ZIP_STORED or info.flag_bits & 0x1:  # compressed or encrypted
                with zf.open(info) as member:
                    out[name] = np.lib.format.read_array(member, allow_pickle=False)
                continue
            # the local header (30 bytes + name + extra) precedes the member's bytes
            fh.seek(info.header_offset)
            local = fh.read(30)
            if len(local) != 30 or local[:4] != b"PK\x03\x04":
                raise ValueError(f"bad local header for {info.filename}")
            start = info.header_offset + 30 + int.from_bytes(local[26:28], "little") + int.from_bytes(local[28:30], "little")
            fh.seek(start)
            version = np.lib.format.read_magic(fh)
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read_header(fh)
            if dtype.hasobject:
                raise ValueError(f"{info.filename} holds Python objects, which would need pickle")
            offset = fh.tell()
            n_bytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
            if offset - start + n_bytes != info.file_size:
                raise ValueError(f"{info.filename}: {info.file_size} bytes stored, the header describes {offset - start + n_bytes}")
            order = "F" if fortran else "C"
            if n_bytes == 0:
                out[name] = np.zeros(shape, dtype=dtype, order=order)
                continue
            if mapped is None:
                mapped = _mmap.mmap(fh.fileno(), 0, access=_mmap.ACCESS_COPY)
            flat = np.frombuffer(mapped, dtype=dtype, count=n_bytes // dtype.itemsize, offset=offset)
            out[name] = flat.reshape(shape, order=order)
    return out


def check_array(name: str, arr: np.ndarray, shape: tuple[int | None, ...], *, source: str) -> np.ndarray:
    """Check ``arr`` has ``shape`` (``None`` matches any length); say exactly what is wrong."""
    if arr.ndim != len(shape) or any(want is not None and got != want for got, want in zip(arr.shape, shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise InputFileError(f"{source}: array {name!r} has shape {arr.shape}, expected {want}")
    return arr


def sha1_of_file(path: str | os.PathLike, *, chunk: int = 1 << 20) -> str:
    """Hex SHA-1 of a file's bytes."""
    h = hashlib.sha1()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()
