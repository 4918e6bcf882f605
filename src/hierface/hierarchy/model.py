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

Loading reads the manifest and checks the *headers* of every array file
against the sizes the manifest records (name, shape, dtype), so a damaged or
mismatched file is reported at once by name; the arrays themselves are read
when first used (nodes, parameters) or memory-mapped (LUT values), so loading
is fast. Every write is atomic; the manifest is written last, so a directory
without one is an unfinished build.
"""

from __future__ import annotations

import datetime as _dt
import logging
import os
import shutil
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from hierface.errors import HierfaceError, ModelFileError
from hierface.hierarchy.lut import ColourLUT
from hierface.hierarchy.node import PARAM_KINDS, NodeModel
from hierface.hierarchy.spec import HierarchySpec, parse_spec
from hierface.io.files import read_json, read_npz, write_json, write_npz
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
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        raise ModelFileError(f"{path}: not a readable .npz array file ({exc}); retrain the model") from None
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
    def load(cls, path: str | os.PathLike) -> "HierarchicalModel":
        """Open a model directory, checking the manifest and every array file's header.

        Raises
        ------
        ModelFileError
            Missing/unreadable files, another format or version, an array of the wrong shape.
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
        if manifest.get("format") != FORMAT_NAME:
            raise ModelFileError(f"{mpath}: format is {manifest.get('format')!r}, expected {FORMAT_NAME!r}")
        if manifest.get("version") not in READABLE_VERSIONS:
            raise ModelFileError(
                f"{mpath}: model format version {manifest.get('version')} is not supported (this hierface reads "
                f"versions {', '.join(map(str, READABLE_VERSIONS))}); retrain the model"
            )
        for key in ("spec", "nodes", "n_frames", "n_used"):
            if key not in manifest:
                raise ModelFileError(f"{mpath}: entry {key!r} is missing; the manifest is damaged - retrain the model")
        try:
            spec = spec_from_dict(manifest["spec"])
        except HierfaceError as exc:
            raise ModelFileError(f"{mpath}: the stored hierarchy spec is invalid ({exc})") from None
        F, N = int(manifest["n_frames"]), int(manifest["n_used"])
        pexp: dict[str, tuple] = {"used": (F,)}
        for node in spec.nodes:
            info = manifest["nodes"].get(node.name)
            if info is None:
                raise ModelFileError(f"{mpath}: node {node.name!r} of the spec has no entry; retrain the model")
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
        return cls(spec, manifest, root=root)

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
        """Record a later training stage (e.g. speech models written into the same directory) in the manifest."""
        if self.root is None:
            raise ModelFileError("save the model before adding stages to it")
        self.manifest.setdefault("stages", {})[name] = info
        write_json(self.root / "manifest.json", self.manifest)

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
            path = self.root / NODE_DIR / f"{name}.npz"
            try:
                arrays = read_npz(path, mmap=True)  # (node files are written uncompressed: mapped, not copied)
            except HierfaceError as exc:
                raise ModelFileError(str(exc)) from None
            node = NodeModel.from_arrays(spec, arrays, source=str(path))
            self._nodes[name] = node
        return self._nodes[name]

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
            node = self.node_model(name)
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
