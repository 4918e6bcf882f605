"""The trained hierarchical model: a directory on disk and the :class:`HierarchicalModel` reading it.

Layout of a model directory::

    manifest.json          format "hierface-model", version, the hierarchy spec, corpus
                           provenance, training settings, per-node sizes / energies /
                           component counts, timings, and "stages" (what has been trained
                           into this directory: "hierarchy" now; speech models add theirs)
    nodes/NODE.npz         the node's six models + reference frame (NodeModel.to_arrays)
    params/KEY.npy         per corpus frame, one float32 .npy per array (format version 2):
                           "used" (F,) bool and, per node, "NODE.c", "NODE.b_x", "NODE.b_g",
                           "NODE.b_l", "NODE.b_h", "NODE.b_s" (F, k), "NODE.pose" (F, 4),
                           "NODE.alpha"/"NODE.beta" (F,); NaN rows for frames not used in
                           training; written chunk by chunk during training, memory-mapped
                           when read. (Version 1 models kept them float64 in one params.npz;
                           they still load.)
    lut/NODE.keys.npz      colour look-up table keys (child nodes; see hierarchy.lut)
    lut/NODE.values.npy    its uint8 hue/saturation rows (memory-mapped)

The manifest also records a checksum of every array of the node, LUT and
later-stage files (``"checksums"``: algorithm and, per file relative to the
model directory, array name -> hex digest; :func:`hierface.io.files.file_checksums`).

Loading checks the manifest's structure and value types, then the *headers* of
every array file against the sizes the manifest records (name, shape, dtype),
so a damaged or mismatched file is reported at once by name; the arrays
themselves are read when first used (nodes, parameters) or memory-mapped (LUT
values), so loading is fast. A node or LUT file's checksums are verified when
it is first read, a later stage's files (``speech/``) at load; ``params.npz``
is compressed, so the zip's own CRC covers it. Array values are range-checked
where a range is known (finite everywhere; PCA components within +-1,
eigenvalues >= 0, triangle indices within the points): small arrays always,
large ones when no checksum vouches for them. A model written before
checksums existed loads with a warning (it still gets every range check).
Every write is atomic; the manifest is written last, so a directory without
one is an unfinished build.
"""

from __future__ import annotations

import datetime as _dt
import logging
import os
import shutil
import zipfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from hierface.errors import HierfaceError, ModelFileError
from hierface.hierarchy.lut import ColourLUT
from hierface.hierarchy.node import PARAM_KINDS, NodeModel
from hierface.hierarchy.spec import HierarchySpec, parse_spec
from hierface.io.files import (ARRAY_READ_ERRORS, CHECKSUM_ALGORITHM, compare_checksums, describe_error,
                               file_checksums, read_json, read_npz, verify_checksums, write_json, write_npz)
from hierface.models.pdm import Pose, fit_similarity

__all__ = ["HierarchicalModel", "FORMAT_NAME", "FORMAT_VERSION", "spec_from_dict", "NODE_DIR", "LUT_DIR"]

log = logging.getLogger(__name__)

FORMAT_NAME = "hierface-model"
FORMAT_VERSION = 2
#: versions this hierface reads (1: parameters in one float64 params.npz)
READABLE_VERSIONS = (1, 2)
NODE_DIR = "nodes"
LUT_DIR = "lut"
PARAMS_FILE = "params.npz"
PARAMS_DIR = "params"
#: dtype of the stored per-frame parameters (format version 2)
PARAMS_DTYPE = np.float32


def param_path(root: str | os.PathLike, key: str) -> Path:
    """File of per-frame array ``key`` (``"used"`` or ``"NODE.KIND"``) in a version-2 model directory."""
    return Path(root) / PARAMS_DIR / f"{key}.npy"


def _check_param_files(root: Path, expected: dict[str, tuple]) -> None:
    """Check the header (shape, dtype) of every version-2 parameter file."""
    from hierface.io.rowfile import npy_data_offset

    for key, shape in expected.items():
        path = param_path(root, key)
        try:
            _, got, dtype = npy_data_offset(path)
        except FileNotFoundError:
            raise ModelFileError(f"{path}: file is missing; the model directory is incomplete - retrain it") from None
        except (OSError, ValueError, EOFError) as exc:
            raise ModelFileError(f"{path}: not a readable .npy array ({exc}); retrain the model") from None
        if dtype.kind not in "bf":
            raise ModelFileError(f"{path}: array {key!r} has dtype {dtype}, expected float32 (or bool)")
        if len(got) != len(shape) or any(w is not None and g != w for g, w in zip(got, shape)):
            raise ModelFileError(f"{path}: array {key!r} has shape {got}, expected {_fmt(shape)}")


def _write_param_files(out: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """Write per-frame arrays as version-2 parameter files (float32; ``used`` bool), atomically each."""
    from hierface.io.files import atomic_path

    (out / PARAMS_DIR).mkdir(parents=True, exist_ok=True)
    for key, arr in arrays.items():
        arr = np.asarray(arr, dtype=bool if key == "used" else PARAMS_DTYPE)
        with atomic_path(param_path(out, key)) as tmp:
            np.save(tmp, arr, allow_pickle=False)


def spec_from_dict(d: dict) -> HierarchySpec:
    """Rebuild a :class:`HierarchySpec` from :meth:`HierarchySpec.to_dict` output (validated)."""
    head = {k: d[k] for k in ("name", "description", "scheme", "unsharp_mask", "unsharp_alpha") if k in d}
    nodes = []
    for n in d.get("nodes", []):
        n = {k: v for k, v in n.items() if v is not None}
        nodes.append(n)
    return parse_spec({"hierarchy": head, "node": nodes}, source=f"{d.get('name', 'spec')} (from model manifest)")


# ----------------------------------------------------------------------------- header checks


def _npz_headers(path: Path) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """name -> (shape, dtype) of every array in an ``.npz``, reading headers only."""
    out = {}
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                with zf.open(info) as fh:
                    version = np.lib.format.read_magic(fh)
                    reader = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                    shape, _fortran, dtype = reader(fh)
                out[info.filename[:-4]] = (tuple(shape), np.dtype(dtype))
    except FileNotFoundError:
        raise ModelFileError(f"{path}: file is missing; the model directory is incomplete - retrain it") from None
    except ARRAY_READ_ERRORS as exc:
        raise ModelFileError(f"{path}: not a readable .npz array file ({describe_error(exc)}); "
                             "retrain the model") from None
    return out


def _fmt(shape) -> str:
    inner = ", ".join("*" if s is None else str(s) for s in shape)
    return f"({inner},)" if len(shape) == 1 else f"({inner})"


def _check_headers(path: Path, headers: dict, expected: dict[str, tuple]) -> None:
    for name, shape in expected.items():
        if name not in headers:
            raise ModelFileError(f"{path}: array {name!r} is missing; the model file is incomplete - retrain it")
        got, dtype = headers[name]
        if dtype.kind not in "biuf":
            raise ModelFileError(f"{path}: array {name!r} has dtype {dtype}, expected a numeric array")
        if len(got) != len(shape) or any(w is not None and g != w for g, w in zip(got, shape)):
            raise ModelFileError(f"{path}: array {name!r} has shape {got}, expected {_fmt(shape)}")


def _pca_shapes(prefix: str, k: int, d: int) -> dict[str, tuple]:
    return {f"{prefix}mean": (d,), f"{prefix}components": (k, d), f"{prefix}eigenvalues": (k,),
            f"{prefix}n_samples": (), f"{prefix}total_variance": ()}


def node_array_shapes(info: dict, n_used: int) -> dict[str, tuple]:
    """Expected (name -> shape) of a node file from its manifest entry."""
    p2, n = 2 * int(info["n_points"]), int(info["n_pixels"])
    kx, kg, t = int(info["shape"]), int(info["grey_level"]), int(info["appearance"])
    out = {"pdm.scale": (), "pdm.energy": (), "warp.reference": (p2 // 2, 2), "warp.triangles": (None, 3),
           "warp.frame_shape": (2,), "glm.normalise": (), "glm.energy": (), "glm.mean_texture": (n,),
           "glm.alphas": (n_used,), "glm.betas": (n_used,), "app.r": (), "app.Q": (kx + kg, t),
           "app.eigenvalues": (t,), "app.n_shape": (), "app.n_samples": (), "app.total_variance": ()}
    out.update(_pca_shapes("pdm.pca.", kx, p2))
    out.update(_pca_shapes("glm.pca.", kg, n))
    for prefix, key in (("lum.", "luminance"), ("hue.", "hue"), ("sat.", "saturation")):
        out.update(_pca_shapes(prefix, int(info[key]), n))
    return out


def param_shapes(name: str, info: dict, n_frames: int) -> dict[str, tuple]:
    dims = {"c": info["appearance"], "b_x": info["shape"], "b_g": info["grey_level"], "b_l": info["luminance"],
            "b_h": info["hue"], "b_s": info["saturation"], "pose": 4}
    out = {}
    for kind in PARAM_KINDS:
        out[f"{name}.{kind}"] = (n_frames, int(dims[kind])) if kind in dims else (n_frames,)
    return out


# ----------------------------------------------------------------------------- manifest checks

#: per-node manifest entries that are counts (non-negative whole numbers)
NODE_COUNTS = ("n_points", "n_pixels", "shape", "grey_level", "appearance", "luminance", "hue", "saturation")


def _is_count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def check_manifest(manifest: Any, mpath: Path) -> None:
    """Check a model manifest's structure and value types (:class:`ModelFileError` naming the entry).

    Format and version first (so another program's JSON is named as such), then
    the entries loading relies on: ``spec`` and ``nodes`` objects, ``n_frames`` /
    ``n_used`` counts, optional ``stages`` / ``checksums`` objects. The per-node
    entries are checked by :func:`check_node_info`.
    """
    retrain = "the manifest is damaged - retrain the model"
    if not isinstance(manifest, dict):
        raise ModelFileError(f"{mpath}: not a model manifest (a JSON object was expected, found "
                             f"{type(manifest).__name__}); {retrain}")
    if manifest.get("format") != FORMAT_NAME:
        raise ModelFileError(f"{mpath}: format is {manifest.get('format')!r}, expected {FORMAT_NAME!r}")
    if manifest.get("version") not in READABLE_VERSIONS:
        raise ModelFileError(
            f"{mpath}: model format version {manifest.get('version')} is not supported (this hierface reads "
            f"versions {', '.join(map(str, READABLE_VERSIONS))}); retrain the model"
        )
    for key in ("spec", "nodes", "n_frames", "n_used"):
        if key not in manifest:
            raise ModelFileError(f"{mpath}: entry {key!r} is missing; {retrain}")
    for key in ("spec", "nodes"):
        if not isinstance(manifest[key], dict):
            raise ModelFileError(f"{mpath}: entry {key!r} must be an object, found "
                                 f"{type(manifest[key]).__name__}; {retrain}")
    for key in ("n_frames", "n_used"):
        if not _is_count(manifest[key]):
            raise ModelFileError(f"{mpath}: entry {key!r} must be a whole number >= 0, found "
                                 f"{manifest[key]!r}; {retrain}")
    if manifest["n_used"] > manifest["n_frames"]:
        raise ModelFileError(f"{mpath}: n_used {manifest['n_used']} is more than n_frames "
                             f"{manifest['n_frames']}; {retrain}")
    for key in ("stages", "settings", "corpus"):
        if key in manifest and not isinstance(manifest[key], dict):
            raise ModelFileError(f"{mpath}: entry {key!r} must be an object; {retrain}")
    if "checksums" in manifest:
        sums = manifest["checksums"]
        ok = (isinstance(sums, dict) and sums.get("algorithm") == CHECKSUM_ALGORITHM
              and isinstance(sums.get("files"), dict)
              and all(isinstance(v, dict) and all(isinstance(h, str) for h in v.values())
                      for v in sums["files"].values()))
        if not ok:
            raise ModelFileError(f"{mpath}: entry 'checksums' is not an object of {CHECKSUM_ALGORITHM} "
                                 f"checksums per file; {retrain}")


def check_node_info(info: Any, name: str, mpath: Path) -> dict:
    """Check one node's manifest entry (an object of counts and a ``lut`` flag); returns it."""
    if info is None:
        raise ModelFileError(f"{mpath}: node {name!r} of the spec has no entry; retrain the model")
    if not isinstance(info, dict):
        raise ModelFileError(f"{mpath}: the entry of node {name!r} must be an object; the manifest is damaged - "
                             "retrain the model")
    for key in NODE_COUNTS:
        if not _is_count(info.get(key)):
            raise ModelFileError(f"{mpath}: node {name!r} entry {key!r} must be a whole number >= 0, found "
                                 f"{info.get(key)!r}; the manifest is damaged - retrain the model")
    if not isinstance(info.get("lut", False), bool):
        raise ModelFileError(f"{mpath}: node {name!r} entry 'lut' must be true or false; the manifest is damaged "
                             "- retrain the model")
    return info


#: arrays above this many bytes are range-checked only when no checksum vouches for them
RANGE_CHECK_ALWAYS_BYTES = 1 << 20
#: largest magnitude accepted in any float array of a model (pixel coordinates, textures, variances)
MAX_MAGNITUDE = 1e9


def _value_range(name: str) -> tuple[float, float]:
    """(low, high) a model array's values must lie in, by its name."""
    last = name.rsplit(".", 1)[-1]
    if last == "components" or name == "app.Q":  # orthonormal basis vectors: every entry within +-1
        return -1.0 - 1e-6, 1.0 + 1e-6
    if last in ("eigenvalues", "residual2", "total_variance", "scale", "energy"):
        return -1e-9, MAX_MAGNITUDE
    return -MAX_MAGNITUDE, MAX_MAGNITUDE


def check_array_ranges(path: Path, arrays: Mapping[str, np.ndarray], *, verified: bool,
                       index_bounds: Mapping[str, int] | None = None) -> None:
    """Range-check a model file's arrays (:class:`ModelFileError` naming the first bad one).

    Float arrays must be finite and within :func:`_value_range`; integer arrays
    named in ``index_bounds`` must lie in ``[0, bound)``. With ``verified`` (the
    file's checksums matched) only arrays up to :data:`RANGE_CHECK_ALWAYS_BYTES`
    are checked: the large ones are then the bytes training wrote.
    """
    for name, arr in arrays.items():
        if arr.size == 0 or (verified and arr.nbytes > RANGE_CHECK_ALWAYS_BYTES):
            continue
        if arr.dtype.kind == "f":
            lo, hi = _value_range(name)
            amin, amax = float(arr.min()), float(arr.max())  # NaN propagates through min/max
            if not (np.isfinite(amin) and np.isfinite(amax)):
                raise ModelFileError(f"{path}: array {name!r} holds NaN or infinite values; the file is damaged - "
                                     "retrain the model")
            if amin < lo or amax > hi:
                raise ModelFileError(f"{path}: array {name!r} holds values from {amin:.4g} to {amax:.4g}, outside "
                                     f"its valid range [{lo:.4g}, {hi:.4g}]; the file is damaged - retrain the model")
        elif index_bounds and name in index_bounds and arr.dtype.kind in "iu":
            if int(arr.min()) < 0 or int(arr.max()) >= index_bounds[name]:
                raise ModelFileError(f"{path}: array {name!r} holds indices outside 0..{index_bounds[name] - 1}; "
                                     "the file is damaged - retrain the model")


def _read_model_npz(path: Path, checksums: dict[str, str] | None = None) -> dict[str, np.ndarray]:
    try:
        return read_npz(path, mmap=True, checksums=checksums)
    except HierfaceError as exc:
        raise ModelFileError(str(exc)) from None


# ----------------------------------------------------------------------------- the model


class HierarchicalModel:
    """A trained hierarchy: per-node models, per-frame parameters and colour look-up tables.

    Build one with :func:`hierface.hierarchy.build.train_hierarchy`, open one with :meth:`load`.

    Attributes
    ----------
    spec : HierarchySpec
    manifest : dict (the ``manifest.json`` contents)
    root : Path or None (the directory it was loaded from / saved to)
    """

    def __init__(self, spec: HierarchySpec, manifest: dict, *, root: Path | None = None,
                 nodes: dict[str, NodeModel] | None = None, params: dict[str, np.ndarray] | None = None) -> None:
        self.spec = spec
        self.manifest = manifest
        self.root = root
        self._nodes: dict[str, NodeModel] = dict(nodes or {})
        self._params = params
        self._luts: dict[str, ColourLUT] = {}
        self._root_points: dict[str, np.ndarray] = {}
        self._verified: set[str] = set()

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_parts(cls, spec: HierarchySpec, nodes: dict[str, NodeModel], params: dict[str, np.ndarray] | None, *,
                   corpus, settings, node_info: dict, timings: dict, n_used: int,
                   root: Path | None = None) -> "HierarchicalModel":
        """A model from trained parts; ``params=None`` with ``root``: the parameter files are already in ``root``."""
        from hierface import __version__

        manifest = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "hierface_version": __version__,
            "spec": spec.to_dict(),
            "corpus": {
                "path": str(Path(corpus.root).resolve()),
                "n_frames": corpus.n_frames, "fps": corpus.fps, "frame_size": list(corpus.frame_size),
                "n_observations": len(corpus.observations),
                "sources": [{"path": s.path, "sha1": s.sha1} for s in corpus.sources],
            },
            "settings": settings.to_dict(),
            "n_frames": int(corpus.n_frames),
            "n_used": int(n_used),
            "nodes": node_info,
            "timings": {k: round(float(v), 3) for k, v in timings.items()},
            "stages": {"hierarchy": {"files": [PARAMS_DIR + "/", NODE_DIR + "/", LUT_DIR + "/"]}},
        }
        return cls(spec, manifest, nodes=nodes, params=params, root=root)

    @classmethod
    def load(cls, path: str | os.PathLike, *, check_stages: bool = True) -> "HierarchicalModel":
        """Open a model directory, checking the manifest and every array file's header.

        With ``check_stages`` the checksums of the later stages' files (``speech/``)
        are verified now; node and LUT files are verified when first read.

        Raises
        ------
        ModelFileError
            Missing/unreadable files, another format or version, a manifest entry of the wrong
            type, an array of the wrong shape, a file that does not match its checksum.
        """
        root = Path(path)
        mpath = root / "manifest.json"
        if not root.is_dir():
            raise ModelFileError(f"{root}: no such model directory; train one with `hierface train`")
        if not mpath.exists():
            raise ModelFileError(f"{root}: not a finished model (no manifest.json); run `hierface train` again")
        try:
            manifest = read_json(mpath)
        except HierfaceError as exc:
            raise ModelFileError(str(exc)) from None
        check_manifest(manifest, mpath)
        try:
            spec = spec_from_dict(manifest["spec"])
        except HierfaceError as exc:
            raise ModelFileError(f"{mpath}: the stored hierarchy spec is invalid ({exc})") from None
        except (TypeError, AttributeError, ValueError) as exc:
            raise ModelFileError(f"{mpath}: the stored hierarchy spec is damaged ({describe_error(exc)}); "
                                 "retrain the model") from None
        F, N = int(manifest["n_frames"]), int(manifest["n_used"])
        pexp: dict[str, tuple] = {"used": (F,)}
        for node in spec.nodes:
            info = check_node_info(manifest["nodes"].get(node.name), node.name, mpath)
            npath = root / NODE_DIR / f"{node.name}.npz"
            _check_headers(npath, _npz_headers(npath), node_array_shapes(info, N))
            pexp.update(param_shapes(node.name, info, F))
            if info.get("lut"):
                kpath = root / LUT_DIR / f"{node.name}.keys.npz"
                _check_headers(kpath, _npz_headers(kpath), {"keys": (N, int(info["luminance"])), "residual2": (N,),
                                                            "frames": (N,), "lo": (2,), "scale": (2,)})
                vpath = root / LUT_DIR / f"{node.name}.values.npy"
                try:
                    v = np.load(vpath, mmap_mode="r", allow_pickle=False)
                except FileNotFoundError:
                    raise ModelFileError(f"{vpath}: file is missing; the model directory is incomplete - retrain it") from None
                except (OSError, ValueError) as exc:
                    raise ModelFileError(f"{vpath}: not a readable .npy array ({exc}); retrain the model") from None
                want = (N, int(info["n_pixels"]), 2)
                if v.shape != want or v.dtype != np.uint8:
                    raise ModelFileError(f"{vpath}: array 'values' has shape {v.shape} and dtype {v.dtype}, "
                                         f"expected {want} uint8")
                del v
        if manifest["version"] == 1:
            ppath = root / PARAMS_FILE
            _check_headers(ppath, _npz_headers(ppath), pexp)
        else:
            _check_param_files(root, pexp)
        model = cls(spec, manifest, root=root)
        if "checksums" not in manifest:
            log.warning("%s: written by an older hierface, without checksums: damaged arrays can only be caught by "
                        "range checks; retrain the model to add them", root)
        elif check_stages:
            for rel in model.stage_files():
                model.verify_file(rel)
        return model

    # ------------------------------------------------------------------ saving

    def save(self, path: str | os.PathLike) -> None:
        """Write the model directory (atomic per file; the manifest last).

        Node models and parameters that were never loaded are copied from the
        directory this model was loaded from.
        """
        out = Path(path)
        out.mkdir(parents=True, exist_ok=True)
        same = self.root is not None and self.root.resolve() == out.resolve()
        (out / NODE_DIR).mkdir(exist_ok=True)
        for node in self.spec.nodes:
            write_npz(out / NODE_DIR / f"{node.name}.npz", self.node_model(node.name).to_arrays(), compress=False)
        if not same:
            self._save_params(out)
            for node in self.spec.nodes:
                if not self.manifest["nodes"][node.name].get("lut"):
                    continue
                src = self._lut_dir()
                dst = out / LUT_DIR
                if src is not None and src.resolve() != dst.resolve():
                    dst.mkdir(exist_ok=True)
                    for suffix in (".keys.npz", ".values.npy"):
                        tmp = dst / f".{node.name}{suffix}.copy"
                        shutil.copyfile(src / f"{node.name}{suffix}", tmp)
                        os.replace(tmp, dst / f"{node.name}{suffix}")
        elif self._params is not None and len(self._params) > 1:
            self._save_params(out)
        written = [f"{NODE_DIR}/{n.name}.npz" for n in self.spec.nodes]
        written += [f"{LUT_DIR}/{n.name}{suffix}" for n in self.spec.nodes if self.manifest["nodes"][n.name].get("lut")
                    for suffix in (".keys.npz", ".values.npy")]
        self.record_checksums(written, out=out, keep_others=same)
        write_json(out / "manifest.json", self.manifest)
        if self.root is None:
            self.root = out

    def _save_params(self, out: Path) -> None:
        """Write every per-frame array into ``out`` in the current format (a version-1 model is converted)."""
        _write_param_files(out, self._all_params())
        if self.manifest.get("version") != FORMAT_VERSION:
            self.manifest["version"] = FORMAT_VERSION
            files = self.manifest.get("stages", {}).get("hierarchy", {}).get("files")
            if files and PARAMS_FILE in files:
                files[files.index(PARAMS_FILE)] = PARAMS_DIR + "/"

    def _lut_dir(self) -> Path | None:
        return None if self.root is None else self.root / LUT_DIR

    def add_stage(self, name: str, info: dict[str, Any]) -> None:
        """Record a later training stage (e.g. speech models written into the same directory) in the manifest.

        The files of the stage's folder ``MODEL/NAME/`` (if there is one) get their
        checksums recorded, replacing any earlier ones of that folder.
        """
        if self.root is None:
            raise ModelFileError("save the model before adding stages to it")
        self.manifest.setdefault("stages", {})[name] = info
        folder = self.root / name
        if folder.is_dir() and "checksums" in self.manifest:
            files = self.manifest["checksums"]["files"]
            for rel in [r for r in files if r.startswith(name + "/")]:
                del files[rel]
            self.record_checksums(sorted(f"{name}/{p.name}" for p in folder.iterdir()
                                         if p.is_file() and not p.name.startswith(".")))
        write_json(self.root / "manifest.json", self.manifest)

    # ------------------------------------------------------------------ checksums

    def record_checksums(self, files: Iterable[str], *, out: Path | None = None, keep_others: bool = True) -> None:
        """Checksum ``files`` (relative to ``out``, default the model's directory) into the manifest.

        The manifest is not written here (:meth:`save` and :meth:`add_stage` do that).
        ``keep_others`` keeps the checksums already recorded for other files.
        """
        out = self.root if out is None else out
        if out is None:
            raise ModelFileError("the model has no directory to checksum files in")
        files = list(files)
        old = self.manifest.get("checksums", {}).get("files", {}) if keep_others else {}
        sums = dict(old)
        for rel in files:
            sums[rel] = file_checksums(out / rel)
        self.manifest["checksums"] = {"algorithm": CHECKSUM_ALGORITHM, "files": sums}
        self._verified = set(files) | (self._verified if keep_others else set())

    def stage_files(self, stage: str | None = None) -> list[str]:
        """Checksummed files of the later stages (not nodes/, lut/), or of folder ``stage`` only."""
        files = self.manifest.get("checksums", {}).get("files", {})
        top = [r for r in files if "/" in r and r.split("/", 1)[0] not in (NODE_DIR, LUT_DIR)]
        return sorted(r for r in top if stage is None or r.startswith(stage + "/"))

    def verify_file(self, rel: str, *, got: Mapping[str, str] | None = None) -> bool:
        """Check file ``rel`` (relative to the model directory) against its recorded checksums, once.

        ``got``: the file's checksums if already computed (:func:`read_npz` fills them in
        while mapping a file), else the file is read for them. Returns False when the model
        has no checksums (written by an older hierface), True when the file matched. Raises
        :class:`ModelFileError` when it does not, or when a model with checksums has none for ``rel``.
        """
        if rel in self._verified:
            return True
        sums = self.manifest.get("checksums")
        if sums is None or self.root is None:
            return False
        if rel not in sums["files"]:
            raise ModelFileError(f"{self.root / 'manifest.json'}: records no checksums for {rel}; the manifest is "
                                 "damaged - retrain the model")
        fix = "the model is damaged - retrain it (or restore the file)"
        if got is None:
            verify_checksums(self.root / rel, sums["files"][rel], error=ModelFileError, fix=fix)
        else:
            compare_checksums(self.root / rel, got, sums["files"][rel], error=ModelFileError, fix=fix)
        self._verified.add(rel)
        return True

    def stage_intact(self, stage: str) -> bool:
        """True if the files of stage folder ``stage`` match their checksums (False if any differs or none are recorded)."""
        files = self.stage_files(stage)
        if not files:
            return "checksums" not in self.manifest  # an older model: nothing to compare with
        try:
            for rel in files:
                self.verify_file(rel)
        except ModelFileError as exc:
            log.info("%s", exc)
            return False
        return True

    # ------------------------------------------------------------------ access

    @property
    def node_names(self) -> list[str]:
        return self.spec.names

    @property
    def n_frames(self) -> int:
        return int(self.manifest["n_frames"])

    @property
    def settings(self) -> dict:
        return dict(self.manifest.get("settings", {}))

    def node_info(self, name: str) -> dict:
        self.spec.node(name)
        return self.manifest["nodes"][name]

    def node_model(self, name: str) -> NodeModel:
        """The :class:`NodeModel` of node ``name`` (read from disk on first use)."""
        spec = self.spec.node(name)
        if name not in self._nodes:
            if self.root is None:
                raise ModelFileError(f"node {name!r} is not in memory and the model has no directory")
            rel = f"{NODE_DIR}/{name}.npz"
            path = self.root / rel
            got: dict[str, str] | None = {} if "checksums" in self.manifest else None
            arrays = _read_model_npz(path, got)  # (node files are written uncompressed: mapped, not copied)
            verified = self.verify_file(rel, got=got)
            n_ref = len(arrays["warp.reference"]) if "warp.reference" in arrays else 0
            check_array_ranges(path, arrays, verified=verified, index_bounds={"warp.triangles": n_ref})
            if self.manifest["nodes"][name].get("lut"):
                self._check_lut_files(name)
            node = NodeModel.from_arrays(spec, arrays, source=str(path))
            self._nodes[name] = node
        return self._nodes[name]

    def _check_lut_files(self, name: str) -> None:
        """Verify node ``name``'s look-up-table files and range-check its keys.

        Done when the node is read, not when its table is: a renderer treats a table
        it cannot open as absent (mean colour, a warning), a damaged one must stop it.
        """
        kpath = self.root / LUT_DIR / f"{name}.keys.npz"
        got: dict[str, str] | None = {} if "checksums" in self.manifest else None
        keys = _read_model_npz(kpath, got)
        verified = self.verify_file(f"{LUT_DIR}/{name}.keys.npz", got=got)
        self.verify_file(f"{LUT_DIR}/{name}.values.npy")
        check_array_ranges(kpath, keys, verified=verified, index_bounds={"frames": self.n_frames})

    def _param(self, key: str) -> np.ndarray:
        """One per-frame array, read from ``params.npz`` on first use (only that array is decompressed)."""
        if self._params is None:
            self._params = {}
        if key not in self._params:
            if self.root is None:
                raise ModelFileError(f"the model has no parameter array {key!r} and no directory")
            if self.manifest.get("version", FORMAT_VERSION) >= 2:
                self._params[key] = _read_param_file(self.root, key)
                return self._params[key]
            path = self.root / PARAMS_FILE
            try:
                with np.load(path, allow_pickle=False) as data:
                    self._params[key] = data[key]
            except KeyError:
                raise ModelFileError(f"{path}: array {key!r} is missing; retrain the model") from None
            except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
                raise ModelFileError(f"{path}: not a readable .npz array file ({exc}); retrain the model") from None
        return self._params[key]

    def _all_params(self) -> dict[str, np.ndarray]:
        keys = ["used"] + [f"{n.name}.{k}" for n in self.spec.nodes for k in PARAM_KINDS]
        return {k: self._param(k) for k in keys}

    @property
    def used(self) -> np.ndarray:
        """(F,) bool: the corpus frames the model was trained on."""
        return self._param("used").astype(bool)

    def params(self, name: str) -> "NodeParams":
        """Per-frame parameters of node ``name``: ``c, b_x, b_g, b_l, b_h, b_s`` (F, k), ``pose`` (F, 4),
        ``alpha, beta`` (F,); NaN rows for unused frames.

        A read-only mapping: each array is read (decompressed) from ``params.npz``
        the first time it is looked up, so ``model.params("mouth")["c"]`` does not
        read the node's large ``b_h`` / ``b_s`` arrays.
        """
        self.spec.node(name)
        return NodeParams(self, name)

    def lut(self, name: str) -> ColourLUT:
        """The colour look-up table of child node ``name`` (values memory-mapped)."""
        info = self.node_info(name)
        if not info.get("lut"):
            raise ModelFileError(f"node {name!r} has no colour look-up table (the root has none; "
                                 "or the model was trained without tables)")
        if name not in self._luts:
            d = self._lut_dir()
            if d is None:
                raise ModelFileError("the model has no directory to read look-up tables from")
            node = self.node_model(name)  # (checks the table's files too)
            self._luts[name] = ColourLUT.load(d / f"{name}.keys.npz", d / f"{name}.values.npy",
                                              n_pixels=node.n_pixels, luminance=node.luminance,
                                              n_rows=int(self.manifest["n_used"]))
        return self._luts[name]

    # ------------------------------------------------------------------ encode / decode

    def encode(self, frame: np.ndarray, landmarks: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
        """Parameters of every node for one (H, W, 3) uint8 frame and its (68, 2) landmarks."""
        lm = np.asarray(landmarks, dtype=np.float64)
        if lm.shape != (68, 2) or not np.all(np.isfinite(lm)):
            raise ValueError(f"landmarks must be a finite (68, 2) array, got shape {lm.shape}")
        return {n.name: self.node_model(n.name).encode(frame, lm) for n in self.spec.nodes}

    def decode(self, name: str, c: np.ndarray, **kw) -> tuple[np.ndarray, np.ndarray]:
        """Node ``name``: appearance parameters -> (model-frame shape (P, 2), luminance (n_pixels,))."""
        return self.node_model(name).decode(c, **kw)

    # ------------------------------------------------------------------ frames

    def mean_shape(self, name: str) -> np.ndarray:
        """(P, 2) mean shape of node ``name`` in its model frame."""
        return self.node_model(name).mean_shape

    def root_mean_landmarks(self) -> np.ndarray:
        """(68, 2) landmarks of the root's mean shape in the root's reference frame (NaN for landmarks the root lacks)."""
        root = self.node_model(self.spec.root.name)
        lm = np.full((68, 2), np.nan)
        k = len(root.spec.landmarks)
        lm[list(root.spec.landmarks)] = root.warp.reference[:k]
        return lm

    def root_frame_points(self, name: str) -> np.ndarray:
        """(P, 2) node ``name``'s mean points placed in the root's shape-free (reference) frame.

        The node's points are computed from the root's mean landmarks (so
        padding points follow the spec); landmarks the root lacks are placed
        by the similarity that best maps the node's mean shape onto the
        points that are known.
        """
        if name not in self._root_points:
            node = self.spec.node(name)
            pts = node.points(self.root_mean_landmarks())
            bad = ~np.all(np.isfinite(pts), axis=1)
            if bad.any():
                mean = self.mean_shape(name)
                if bad.sum() > len(pts) - 2:
                    raise ModelFileError(f"node {name!r} shares fewer than 2 points with the root; cannot place it")
                s, R, t = fit_similarity(mean[~bad], pts[~bad], scale=True)
                pts[bad] = s * mean[bad] @ R.T + t
            self._root_points[name] = pts
        return self._root_points[name].copy()

    def model_to_root(self, name: str) -> Pose:
        """Similarity from node ``name``'s model frame to the root's reference frame (least squares on its mean points)."""
        s, R, t = fit_similarity(self.mean_shape(name), self.root_frame_points(name), scale=True)
        return Pose(float(t[0]), float(t[1]), float(np.arctan2(R[1, 0], R[0, 0])), float(s))

    def summary(self) -> list[dict]:
        """One row per node: sizes and component counts (for printing)."""
        rows = []
        for n in self.spec.top_down():
            info = self.manifest["nodes"][n.name]
            rows.append({"node": n.name, "parent": n.parent or "-", "points": info["n_points"],
                         "pixels": info["n_pixels"], "shape": info["shape"], "grey": info["grey_level"],
                         "app": info["appearance"], "lum": info["luminance"], "hue": info["hue"],
                         "sat": info["saturation"], "lut": bool(info.get("lut"))})
        return rows

    def __repr__(self) -> str:
        return f"HierarchicalModel({self.spec.name}, nodes={self.node_names}, root={self.root})"


def _read_param_file(root: Path, key: str) -> np.ndarray:
    """A version-2 per-frame array, memory-mapped read-only."""
    path = param_path(root, key)
    try:
        return np.load(path, mmap_mode="r", allow_pickle=False)
    except FileNotFoundError:
        raise ModelFileError(f"{path}: array {key!r} is missing; retrain the model") from None
    except (OSError, ValueError) as exc:
        raise ModelFileError(f"{path}: not a readable .npy array ({exc}); retrain the model") from None


class NodeParams(Mapping):
    """The per-frame parameter arrays of one node, read lazily (see :meth:`HierarchicalModel.params`)."""

    def __init__(self, model: HierarchicalModel, name: str) -> None:
        self._model = model
        self._name = name

    def __getitem__(self, kind: str) -> np.ndarray:
        if kind not in PARAM_KINDS:
            raise KeyError(kind)
        return self._model._param(f"{self._name}.{kind}")

    def __iter__(self):
        return iter(PARAM_KINDS)

    def __len__(self) -> int:
        return len(PARAM_KINDS)

    def __repr__(self) -> str:
        return f"NodeParams({self._name!r}, kinds={list(PARAM_KINDS)})"
