"""Safe file formats: atomic writes, JSON manifests and pickle-free ``.npz``.

A corpus or a model is a directory holding a JSON manifest and ``.npz``
arrays. Every write goes to a temporary file in the same directory and is
renamed into place, so a crash never leaves a half-written file behind.
Arrays are always loaded with ``allow_pickle=False``: a file from a stranger
cannot run code.

:func:`file_checksums` gives a checksum per array of an ``.npz`` / ``.npy``
file (a model records them in its manifest and checks them when it reads the
file: memory-mapped arrays are not covered by the zip's CRC). Output paths a
user names are checked before long work starts (:func:`check_output_file`,
:func:`check_output_dir`).
"""

from __future__ import annotations

import hashlib
import json
import mmap as _mmap
import os
import tempfile
import tokenize
import zipfile
from collections.abc import Callable, Iterable, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

import xxhash

from hierface.errors import HierfaceError, InputFileError

#: the checksum :func:`file_checksums` computes (XXH3, 64 bit: ~4 GB/s on one core, a 64-bit hex digest)
CHECKSUM_ALGORITHM = "xxh3_64"
#: :func:`file_checksums`' key for a file that is not an array file (its whole bytes)
WHOLE_FILE = "*"
_BLOCK = 1 << 22


#: what reading a damaged ``.npy`` / ``.npz`` can raise: numpy parses the ``.npy`` header (a Python
#: literal, never executed) with the tokenizer, so a garbled header gives SyntaxError or TokenError
ARRAY_READ_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, SyntaxError, tokenize.TokenError,
                     TypeError, KeyError, OverflowError, MemoryError)


def describe_error(exc: BaseException, *, limit: int = 120) -> str:
    """``exc`` as one printable line of at most ``limit`` characters (for messages about damaged files)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    text = "".join(c if c.isprintable() else "?" for c in text)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class OutputPathError(HierfaceError):
    """An output path (``--out``) names something that cannot be written."""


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


@dataclass(frozen=True)
class RowBlocks:
    """An array that :func:`write_npz` writes block by block, never holding it whole.

    ``blocks()`` yields consecutive row blocks (each ``(n_i,) + shape[1:]``) whose rows add up to
    ``shape[0]``; they are converted to ``dtype``.
    """

    shape: tuple[int, ...]
    dtype: Any
    blocks: Callable[[], Iterable[np.ndarray]]


def write_npz(path: str | os.PathLike, arrays: Mapping[str, "np.ndarray | RowBlocks"], *,
              compress: bool = True) -> None:
    """Write named arrays to ``path`` (``.npz``) atomically. Object arrays are refused.

    A :class:`RowBlocks` value (uncompressed files only) is streamed into its member block by
    block; the file is the same as ``numpy.savez`` writes.
    """
    streamed = {k for k, v in arrays.items() if isinstance(v, RowBlocks)}
    for name, arr in arrays.items():
        if name not in streamed and np.asarray(arr).dtype == object:
            raise TypeError(f"array {name!r} has dtype object, which would need pickle")
    if streamed and compress:
        raise ValueError("arrays written block by block need compress=False")
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as fh:
            if not streamed:
                (np.savez_compressed if compress else np.savez)(fh, **{k: np.asarray(v) for k, v in arrays.items()})
                return
            with zipfile.ZipFile(fh, mode="w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
                for name, arr in arrays.items():
                    with zf.open(name + ".npy", "w", force_zip64=True) as member:
                        if name in streamed:
                            _write_row_blocks(member, arr, name)
                        else:
                            np.lib.format.write_array(member, np.asanyarray(arr), allow_pickle=False)


def _write_row_blocks(member, arr: RowBlocks, name: str) -> None:
    dtype = np.dtype(arr.dtype)
    shape = tuple(int(n) for n in arr.shape)
    header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape}
    np.lib.format.write_array_header_2_0(member, header)
    rows = 0
    for block in arr.blocks():
        block = np.ascontiguousarray(block, dtype=dtype)
        if block.shape[1:] != shape[1:]:
            raise ValueError(f"array {name!r}: a block of shape {block.shape} does not fit {shape}")
        member.write(block.tobytes())
        rows += block.shape[0]
    if rows != shape[0]:
        raise ValueError(f"array {name!r}: the blocks hold {rows} rows, expected {shape[0]}")


def read_npz(path: str | os.PathLike, *, mmap: bool = False,
             checksums: dict[str, str] | None = None) -> dict[str, np.ndarray]:
    """Load every array of an ``.npz`` file, never unpickling.

    With ``mmap``, members stored uncompressed (``write_npz(..., compress=False)``) are
    memory-mapped copy-on-write instead of read: nothing is copied and pages are read when
    first touched (a model's large PCA bases, of which a renderer uses a part). The zip's CRC
    is then not checked (the ``.npy`` headers and the array sizes are); compressed members are
    read as usual. Given a dict ``checksums``, it is filled with every array's
    :func:`file_checksums` value, read from the file rather than the map (so the check leaves
    the pages a caller never uses unmapped and out of its resident memory).
    """
    path = Path(path)
    try:
        if mmap:
            try:
                return _read_npz_mapped(path, checksums)
            except OSError as exc:  # e.g. a file system that cannot map files: read it instead
                if isinstance(exc, FileNotFoundError):
                    raise
        if checksums is not None:
            checksums.update(file_checksums(path))
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise InputFileError(f"{path}: file not found") from None
    except ARRAY_READ_ERRORS as exc:
        raise InputFileError(f"{path}: not a readable .npz array file ({describe_error(exc)})") from None


def _member_start(fh, info: zipfile.ZipInfo) -> int:
    """File offset of a stored zip member's bytes (its local header, 30 bytes + name + extra, precedes them)."""
    fh.seek(info.header_offset)
    local = fh.read(30)
    if len(local) != 30 or local[:4] != b"PK\x03\x04":
        raise ValueError(f"bad local header for {info.filename}")
    return info.header_offset + 30 + int.from_bytes(local[26:28], "little") + int.from_bytes(local[28:30], "little")


def _is_stored(info: zipfile.ZipInfo) -> bool:
    return info.compress_type == zipfile.ZIP_STORED and not info.flag_bits & 0x1  # not compressed or encrypted


def _read_npz_mapped(path: Path, checksums: dict[str, str] | None = None) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    with zipfile.ZipFile(path) as zf, open(path, "rb") as fh:
        # one copy-on-write map of the whole file (one file descriptor), shared by its arrays
        mapped = _mmap.mmap(fh.fileno(), 0, access=_mmap.ACCESS_COPY)
        for info in zf.infolist():
            if not info.filename.endswith(".npy"):
                continue
            name = info.filename[:-4]
            if not _is_stored(info):
                if checksums is not None:
                    with zf.open(info) as member:
                        checksums[name] = _hash_stream(member)
                with zf.open(info) as member:
                    out[name] = np.lib.format.read_array(member, allow_pickle=False)
                continue
            start = _member_start(fh, info)
            if checksums is not None:  # read, not hashed from the map: untouched pages stay unread
                checksums[name] = _hash_file_span(fh, start, info.file_size)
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


# ----------------------------------------------------------------------------- checksums


def _hash_stream(stream, size: int | None = None) -> str:
    """Checksum of what ``stream`` reads (at most ``size`` bytes), block by block: read, not mapped, so a
    large file's pages never count in this process's resident memory."""
    h = xxhash.xxh3_64()
    buf = memoryview(bytearray(_BLOCK))
    left = size
    while left is None or left > 0:
        n = stream.readinto(buf if left is None or left >= _BLOCK else buf[:left])
        if not n:
            break
        h.update(buf[:n])
        left = None if left is None else left - n
    if left:
        raise EOFError("the file ends inside an array")
    return h.hexdigest()


def _hash_file_span(fh, start: int, size: int) -> str:
    """Checksum of ``size`` bytes of an open file from ``start``."""
    fh.seek(start)
    return _hash_stream(fh, size)


def file_checksums(path: str | os.PathLike) -> dict[str, str]:
    """Checksum (:data:`CHECKSUM_ALGORITHM`, hex) of every array in an ``.npz`` or ``.npy`` file.

    An array's checksum covers its whole ``.npy`` record (header and data) as
    stored: a flipped byte anywhere in it, or a changed shape or dtype, changes
    it. Members of an ``.npz`` are keyed by array name; a ``.npy`` file's one
    array is keyed ``"values"``; any other file gets one checksum of all its
    bytes under :data:`WHOLE_FILE`. Stored bytes are read block by block (never
    memory-mapped, so hashing a large table adds nothing to the resident memory);
    compressed members are hashed as they decompress.

    Raises
    ------
    OSError, zipfile.BadZipFile, EOFError
        The file is missing or not a readable zip (the caller names the file).
    """
    path = Path(path)
    if path.suffix != ".npz":
        with open(path, "rb") as fh:
            return {"values" if path.suffix == ".npy" else WHOLE_FILE: _hash_stream(fh)}
    out = {}
    with zipfile.ZipFile(path) as zf, open(path, "rb") as fh:
        for info in zf.infolist():
            if not info.filename.endswith(".npy"):
                continue
            name = info.filename[:-4]
            if _is_stored(info):
                out[name] = _hash_file_span(fh, _member_start(fh, info), info.file_size)
            else:  # compressed: hash what it decompresses to (the zip's CRC is checked on the way)
                with zf.open(info) as member:
                    out[name] = _hash_stream(member)
    return out


def verify_checksums(path: str | os.PathLike, expected: Mapping[str, str], *,
                     error: type[HierfaceError] = InputFileError, fix: str = "restore or rebuild it") -> None:
    """Check ``path``'s :func:`file_checksums` against ``expected``; raise ``error`` naming the first mismatch.

    ``fix`` is the advice at the end of the message.
    """
    path = Path(path)
    try:
        got = file_checksums(path)
    except FileNotFoundError:
        raise error(f"{path}: file is missing; {fix}") from None
    except ARRAY_READ_ERRORS as exc:
        raise error(f"{path}: not a readable array file ({describe_error(exc)}); {fix}") from None
    compare_checksums(path, got, expected, error=error, fix=fix)


def compare_checksums(path: str | os.PathLike, got: Mapping[str, str], expected: Mapping[str, str], *,
                      error: type[HierfaceError] = InputFileError, fix: str = "restore or rebuild it") -> None:
    """Raise ``error`` naming ``path`` and the first array whose checksum in ``got`` differs from ``expected``."""
    for name in sorted(set(expected) | set(got)):
        if name not in got:
            raise error(f"{path}: array {name!r} is missing; {fix}")
        if name not in expected:
            raise error(f"{path}: holds an array {name!r} that was not written with it; {fix}")
        if got[name] != expected[name]:
            what = "the file" if name == WHOLE_FILE else f"array {name!r}"
            raise error(f"{path}: {what} does not match the checksum recorded when it was written "
                        f"(damaged or changed since); {fix}")


# ----------------------------------------------------------------------------- output paths


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _unwritable(folder: Path) -> str | None:
    """Why files cannot be made in the existing folder ``folder`` (None if they can)."""
    try:
        if os.statvfs(folder).f_flag & os.ST_RDONLY:
            return "read-only file system"
    except (OSError, AttributeError):
        pass
    return None if os.access(folder, os.W_OK | os.X_OK) else "permission denied"


def _check_writable_place(path: Path, option: str) -> None:
    """The folder ``path`` would be made in exists as a writable directory (or can be made in one)."""
    parent = _nearest_existing(path.parent)
    if not parent.is_dir():
        raise OutputPathError(f"{option} {path}: {parent} is a file, not a folder; choose another {option}")
    reason = _unwritable(parent)
    if reason:
        raise OutputPathError(f"{option} {path}: cannot write in {parent} ({reason}); choose another {option}")


def check_output_file(path: str | os.PathLike, *, option: str = "--out") -> Path:
    """Check that a file can be written at ``path`` before long work starts; returns it as a Path.

    Refused (:class:`OutputPathError`, one line naming ``path`` and ``option``):
    an existing folder at ``path``, a file where a parent folder should be, a
    place that is not writable (permissions or a read-only file system). An
    existing *file* at ``path`` is fine (it is replaced atomically). Nothing is
    created.
    """
    path = Path(path)
    if path.is_dir():
        raise OutputPathError(f"{option} {path}: is a folder; name a file (e.g. {path / 'out'}{path.suffix})")
    if path.exists() and not os.access(path, os.W_OK) and not os.access(path.parent, os.W_OK):
        raise OutputPathError(f"{option} {path}: exists and cannot be replaced (permission denied)")
    _check_writable_place(path, option)
    return path


def check_output_dir(path: str | os.PathLike, *, option: str = "--out") -> Path:
    """Check that ``path`` is, or can be made as, a writable folder; returns it as a Path.

    Refused (:class:`OutputPathError`): an existing file at ``path`` or at one
    of its parents, a folder that is not writable. Nothing is created.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputPathError(f"{option} {path}: is a file, not a folder; choose another {option}")
    if path.is_dir():
        reason = _unwritable(path)
        if reason:
            raise OutputPathError(f"{option} {path}: cannot write in this folder ({reason}); choose another {option}")
        return path
    _check_writable_place(path, option)
    return path


def user_cache_dir() -> Path:
    """Where derived files that do not belong in a shared input folder are cached.

    ``$HIERFACE_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/hierface``, else
    ``~/.cache/hierface``. Not created here.
    """
    env = os.environ.get("HIERFACE_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "hierface"
