"""Build every node of a hierarchy from a corpus, streaming (thesis Sec. 4.1, 4.5-4.8, App. A).

:func:`train_hierarchy` makes four passes, none of which holds the textures
of all frames:

1. **landmarks** (no decoding, :func:`shape_pass`): per node, the PDM (Procrustes + PCA) on the
   node's points of every used frame (a temporary of the pass); its mean shape placed in a pixel frame
   gives the node's reference frame (:class:`~hierface.models.warp.PiecewiseAffineWarp`).
2. **subsample** (decoding, sampling only ``subsample`` seeded frames, in ``jobs`` threads): the
   photometric normalisation mean of each node's luminance by the thesis's
   iteration (:func:`~hierface.models.texture.normalise_textures`), and the
   value range of hue/saturation for the look-up tables' uint8 codes.
3. **texture** (decoding every used frame): per node, shape-free Y, I, Q
   textures are buffered in chunks of ``chunk_size`` frames; each full chunk
   becomes four chunk PCAs (normalised Y, raw Y, I, Q), and per (node, channel)
   the chunk models are merged by eigenspace addition
   (:meth:`~hierface.models.pca.PCAModel.merge`) along the fixed binary tree of
   :mod:`hierface.cluster.tree` (:class:`StreamingPCA`; on a Dask cluster the
   same chunks and tree run as tasks, :mod:`hierface.cluster.train_tasks`).
   Every chunk and merged model is truncated to ``merge_energy`` of its variance
   (and at most ``max_components``) before its components are formed, which
   bounds memory and time. The look-up tables' I/Q rows are written to disk chunk
   by chunk. Nodes of at most 2048 pixels (model1's eyes, mouth and eyebrows) are reduced
   exactly instead: each chunk gives its scatter matrix and the sums are added along the same
   tree (:mod:`hierface.models.scatter`; one ``D x D`` eigendecomposition at the end, the batch
   PCA of all frames, for less CPU than the merges). Finally every PCA is truncated to the
   node's energy (98 %).
4. **encoding** (decoding again, blocks of raw frames): per block, each node (in ``jobs``
   threads) samples its textures and writes every used frame's ``b_g, b_l, b_h, b_s``
   to the parameter files (``params/NODE.KIND.npy``, float32), and the
   scatter of ``[r b_x; b_g]`` is accumulated; then the combined appearance model
   (:meth:`~hierface.models.appearance.AppearanceModel.from_scatter`), each frame's
   ``c`` (chunk by chunk from the stored ``b_g``) and the look-up tables' keys.

What stays in memory grows by under 1 KB per frame (the corpus's landmarks, ``alpha``/``beta``,
the child nodes' residuals and colour scores): each node's points and shape parameters are
computed from the landmarks block by block where a pass needs them (:class:`ShapeRows`); the
per-frame parameters, the look-up tables and their keys go to disk chunk by chunk (the keys
are read back from the ``b_l`` files into the keys file block by block).
"""

from __future__ import annotations

import logging
import os
import queue
import shutil
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hierface.cluster.tree import TreeReducer
from hierface.corpus.store import Corpus
from hierface.errors import CorpusError, SpecError
from hierface.hierarchy.lut import ColourLUT, LUTValueWriter, colour_outlier_scores, quantisation_range
from hierface.hierarchy.node import DEFAULT_MARGIN, NodeModel, TextureSampler
from hierface.io.files import RowBlocks, read_npz, write_npz
from hierface.hierarchy.spec import HierarchySpec, NodeSpec, check_geometry
from hierface.models.appearance import AppearanceModel, shape_weight
from hierface.models.pca import NEGLIGIBLE_RTOL, PCAModel, n_components_for_energy
from hierface.models.pdm import PointDistributionModel
from hierface.models.scatter import EXACT_MAX_DIM, ScatterSum
from hierface.models.texture import GreyLevelModel, normalise_texture, normalise_textures
from hierface.models.warp import PiecewiseAffineWarp

__all__ = ["TrainSettings", "train_hierarchy", "shape_pass", "ShapeRows", "select_frames", "chunk_pca",
           "StreamingPCA", "node_energy", "channel_data", "save_pca", "load_pca", "save_partial", "load_partial",
           "exact_channel"]

log = logging.getLogger(__name__)

#: texture channels modelled per node: name -> what is fed to the PCA
CHANNELS = ("glm", "lum", "hue", "sat")
#: folder (inside the model directory) for partial models waiting in the merge tree; removed after the pass
SPILL_DIR = ".stream"


#: default cap on the face width in the reference frames (pixels); GRID's ~100-px face is below it
MAX_FACE_PX = 128.0


@dataclass(frozen=True)
class TrainSettings:
    """Options of :func:`train_hierarchy` (stored in the model manifest).

    Attributes
    ----------
    energy : float or None
        Energy for every model of every node; ``None`` uses each node's spec
        ``energy`` or 0.98.
    chunk_size : int
        Frames per chunk PCA (<= 1000 as in App. A.1.3).
    merge_energy : float or None
        Truncation of the running (and chunk) models at every merge; ``None``
        keeps every non-negligible component (exact, slow, large).
    max_components : int or None
        Cap on the running (and therefore the final) texture models' size during
        streaming (default 800). Noisy video spreads variance thinly: without a cap the
        face node's running models grow past 4,000 components on the 9-minute corpus
        (> 5 GB, > 13 min); with it, a model may hold a little less than its energy
        target (the manifest records the energy each model holds).
    subsample : int
        Frames used to estimate the photometric normalisation mean and the LUT ranges.
    observations : int or None
        Train on the first N observations only (``None``: all).
    seed : int
        Seed of the subsample.
    margin : int
        Pixels around the mean shape in each reference frame.
    max_face_px : float or None
        Cap on the face's width in the reference frames (the root node's mean
        landmark extent, default 128 px): a larger (HD) face is modelled in
        frames shrunk to this width (:attr:`PointDistributionModel.frame_scale`),
        so texture sizes, memory and time stay bounded; output is still drawn at
        the source resolution. ``None``: no cap (reference frames in pixels).
    luts : bool
        Build the colour look-up tables of the child nodes.
    """

    energy: float | None = None
    chunk_size: int = 1000
    merge_energy: float | None = 0.99
    max_components: int | None = 800
    subsample: int = 500
    observations: int | None = None
    seed: int = 0
    margin: int = DEFAULT_MARGIN
    luts: bool = True
    max_face_px: float | None = MAX_FACE_PX

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        if d["max_face_px"] == MAX_FACE_PX:
            del d["max_face_px"]  # the default (models from before the cap compare equal); nodes record frame_scale
        return d

    def check(self) -> None:
        if self.max_face_px is not None and not (np.isfinite(self.max_face_px) and self.max_face_px >= 16):
            raise SpecError(f"max_face_px must be at least 16 (or None), got {self.max_face_px}")
        if self.energy is not None and not 0 < self.energy <= 1:
            raise SpecError(f"energy must be in (0, 1], got {self.energy}")
        if not 2 <= self.chunk_size <= 1000:
            raise SpecError(f"chunk size must be in 2..1000 (App. A.1.3 uses 1000), got {self.chunk_size}")
        if self.merge_energy is not None and not 0 < self.merge_energy <= 1:
            raise SpecError(f"merge energy must be in (0, 1], got {self.merge_energy}")
        if self.subsample < 2:
            raise SpecError(f"the normalisation subsample needs at least 2 frames, got {self.subsample}")
        if self.observations is not None and self.observations < 1:
            raise SpecError(f"--observations must be >= 1, got {self.observations}")


def node_energy(node: NodeSpec, settings: TrainSettings) -> float:
    """The energy used for a node: the ``--energy`` setting, else the node's spec value, else 0.98."""
    if settings.energy is not None:
        return float(settings.energy)
    return float(node.energy) if node.energy is not None else 0.98


def reference_scale(spec: HierarchySpec, landmarks: np.ndarray, *, max_face_px: float | None = MAX_FACE_PX) -> float:
    """Reference-frame scale (<= 1) that keeps the root's median face width within ``max_face_px``.

    ``landmarks`` (N, 68, 2) of the training frames; the width is the root node's
    landmark extent along x.
    """
    if max_face_px is None:
        return 1.0
    pts = spec.root.points(np.asarray(landmarks, dtype=np.float64))
    width = float(np.median(np.ptp(pts[..., 0], axis=-1)))
    return 1.0 if width <= max_face_px else float(max_face_px / width)


def select_frames(corpus: Corpus, *, observations: int | None = None) -> np.ndarray:
    """Boolean (F,) mask of the frames to train on: with a face, finite landmarks, not flagged unusable
    (:mod:`hierface.corpus.quality`), in the chosen observations."""
    lm = corpus.landmarks
    used = ~np.asarray(corpus.no_face, dtype=bool) & np.all(np.isfinite(lm), axis=(1, 2))
    used &= np.asarray(corpus.unusable) == 0
    if observations is not None:
        obs = corpus.observations
        if observations > len(obs):
            raise CorpusError(f"{corpus.root}: --observations {observations} but the corpus has only {len(obs)}")
        keep = np.zeros_like(used)
        for o in obs[:observations]:
            keep[o.frame_start:o.frame_stop] = True
        used &= keep
    return used


# --------------------------------------------------------------------------------------
# chunked PCA
# --------------------------------------------------------------------------------------


def chunk_pca(X: np.ndarray, *, keep_energy: float | None = None, max_components: int | None = None) -> PCAModel:
    """PCA of one chunk (n, D), computing only the components that will be kept.

    Uses the Turk-Pentland Gram matrix (App. A.1.1) when ``D >= n`` and the
    covariance otherwise; ``keep_energy``/``max_components`` truncate the
    chunk model *before* its eigenvectors are formed (the expensive step).
    ``total_variance_`` is the chunk's full variance either way, so energies
    stay measured against the data's true total.
    """
    X = np.asarray(X)
    converted = X.dtype != np.float64
    X = X.astype(np.float64) if converted else X
    n, d = X.shape
    mean = X.mean(axis=0)
    if n < 2:
        return PCAModel(mean, np.zeros((0, d)), np.zeros(0), n, total_variance=0.0)
    if converted:  # our own copy: centred in place (one chunk-sized float64 array, not two)
        G = X
        G -= mean
    else:
        G = X - mean
    del X
    total = float(np.einsum("ij,ij->", G, G))
    if d >= n:
        w, V = np.linalg.eigh(G @ G.T)
    else:
        w, V = np.linalg.eigh(G.T @ G)
    w, V = w[::-1], V[:, ::-1]
    k = int(np.count_nonzero(w > max(NEGLIGIBLE_RTOL * w[0], 1e-24 * total))) if w[0] > 0 else 0
    if keep_energy is not None and k:
        k = min(k, n_components_for_energy(w[:k], keep_energy, total))
    if max_components is not None:
        k = min(k, int(max_components))
    w, V = w[:k], V[:, :k]
    if d >= n:
        comps = (V.T @ G) / np.sqrt(w)[:, None]
        if k and w[k - 1] < _QR_BELOW * w[0]:
            # tiny kept eigenvalues: their snapshot vectors lose orthogonality (round-off grows as
            # w[0] / w[i]); one Gram-Schmidt pass (QR) restores it. Truncated chunks skip this cost.
            q, _ = np.linalg.qr(comps.T)
            comps = np.ascontiguousarray((q * np.sign(np.einsum("ij,ji->i", comps, q))).T)
    else:
        comps = np.ascontiguousarray(V.T)
    if k:
        idx = np.argmax(np.abs(comps), axis=1)
        comps *= np.sign(comps[np.arange(k), idx])[:, None]
    return PCAModel(mean, comps, w / (n - 1), n, total_variance=total / (n - 1))


#: snapshot components are re-orthonormalised when the smallest kept eigenvalue is below this
#: fraction of the largest (the loss of orthogonality is about 1e-16 times their ratio).
_QR_BELOW = 1e-8


def save_pca(path: str | os.PathLike, model: PCAModel) -> Path:
    """Write a PCA model to an uncompressed ``.npz`` (a spilled or distributed partial model)."""
    write_npz(path, model.to_arrays(), compress=False)
    return Path(path)


def load_pca(path: str | os.PathLike) -> PCAModel:
    """Read a model written by :func:`save_pca`."""
    return PCAModel.from_arrays(read_npz(path), source=str(path))


def save_partial(path: str | os.PathLike, part: "PCAModel | ScatterSum") -> Path:
    """Write a partial model of a stream (a chunk or merged PCA, or an exact scatter sum) to ``.npz``."""
    write_npz(path, part.to_arrays(), compress=False)
    return Path(path)


def load_partial(path: str | os.PathLike) -> "PCAModel | ScatterSum":
    """Read a file written by :func:`save_partial` (a scatter sum has a ``scatter`` array)."""
    arrays = read_npz(path)
    if "scatter" in arrays:
        return ScatterSum.from_arrays(arrays, source=str(path))
    return PCAModel.from_arrays(arrays, source=str(path))


def exact_channel(n_pixels: int) -> bool:
    """Whether a node's channels are reduced exactly by scatter sums (:mod:`hierface.models.scatter`)
    rather than by eigenspace addition: textures of at most :data:`~hierface.models.scatter.EXACT_MAX_DIM`
    pixels."""
    return int(n_pixels) <= EXACT_MAX_DIM


def leaf_model(X: np.ndarray, *, exact: bool, merge_energy: float | None,
               max_components: int | None) -> "PCAModel | ScatterSum":
    """One chunk's partial model: its scatter sum (``exact``) or its truncated chunk PCA."""
    if exact:
        return ScatterSum.from_rows(X)
    return chunk_pca(X, keep_energy=merge_energy, max_components=max_components)


def merge_partials(a: "PCAModel | ScatterSum", b: "PCAModel | ScatterSum", *, merge_energy: float | None,
                   max_components: int | None) -> "PCAModel | ScatterSum":
    """Two partial models of the same stream merged: exactly (scatter sums) or by eigenspace addition."""
    if isinstance(a, ScatterSum):
        return a.merge(b)
    return a.merge(b, energy=merge_energy, n_components=max_components)


def finish_partial(part: "PCAModel | ScatterSum", *, merge_energy: float | None,
                   max_components: int | None) -> PCAModel:
    """A stream's root as a PCA, truncated like every merged model (a scatter sum is decomposed here)."""
    if isinstance(part, ScatterSum):
        return part.to_pca(energy=merge_energy, n_components=max_components)
    return part


def partial_components(part: "PCAModel | ScatterSum") -> int:
    """Components a partial model holds (a scatter sum holds none until it is decomposed)."""
    return part.n_components if isinstance(part, PCAModel) else 0


class StreamingPCA:
    """A running PCA fed chunk by chunk (App. A.1.3), merged along a fixed binary tree.

    Every chunk becomes a chunk model (:func:`chunk_pca`, truncated to ``merge_energy`` and
    ``max_components``); chunk models are merged by eigenspace addition along the tree of
    :func:`hierface.cluster.tree.merge_plan` (neighbours first), and every merged model is
    truncated the same way before its components are formed. The tree is the same one a
    cluster uses (:mod:`hierface.cluster.dask_run`), so both give the same model.

    With ``exact=True`` (low-dimensional channels, :func:`exact_channel`) every chunk becomes its
    scatter sum instead and the sums are added along the same tree; the root's one eigendecomposition
    is the batch PCA of all rows (:mod:`hierface.models.scatter`), truncated like a merged model.

    Parameters
    ----------
    merge_energy, max_components : truncation of every chunk and merged model (``None``: none).
    spill_dir : optional folder; models waiting for their merge partner (at most ``log2(chunks) + 1``
        of them, the latest included) are written there instead of being held in memory, so a node's
        four streams hold nothing between chunks.
    exact : bool
        Sum scatter matrices (``O(D^2)`` memory per held item) instead of merging eigenspaces.
    """

    def __init__(self, *, merge_energy: float | None, max_components: int | None,
                 spill_dir: str | os.PathLike | None = None, exact: bool = False) -> None:
        self.merge_energy = merge_energy
        self.max_components = max_components
        self.exact = bool(exact)
        self.n_chunks = 0
        #: the most components any chunk, merged or final model held
        self.peak_components = 0
        #: CPU seconds (of the threads that ran them) of the chunk models, of the merges (an exact
        #: stream's final eigendecomposition included)
        self.chunk_cpu_s = self.merge_cpu_s = 0.0
        self._spill_dir = None if spill_dir is None else Path(spill_dir)
        self._spilled = 0
        self._tree: TreeReducer = TreeReducer(self._merge, release=self._release,
                                              spill=self._spill if spill_dir is not None else None,
                                              spill_top=spill_dir is not None)

    def _load(self, item: "PCAModel | ScatterSum | Path") -> "PCAModel | ScatterSum":
        return load_partial(item) if isinstance(item, Path) else item

    def _merge(self, a, b) -> "PCAModel | ScatterSum":
        t0 = time.thread_time()
        m = merge_partials(self._load(a), self._load(b), merge_energy=self.merge_energy,
                           max_components=self.max_components)
        self.peak_components = max(self.peak_components, partial_components(m))
        self.merge_cpu_s += time.thread_time() - t0
        return m

    def _spill(self, item):
        if isinstance(item, Path):
            return item
        self._spilled += 1
        return save_partial(self._spill_dir / f"part{self._spilled}.npz", item)

    @staticmethod
    def _release(item) -> None:
        if isinstance(item, Path):
            item.unlink(missing_ok=True)

    def leaf(self, X: np.ndarray) -> tuple["PCAModel | ScatterSum", float]:
        """One chunk's partial model and the CPU seconds it took; reads ``X`` only and changes nothing,
        so the leaves of later chunks may be made (in other threads) while earlier ones are added."""
        t0 = time.thread_time()
        part = leaf_model(X, exact=self.exact, merge_energy=self.merge_energy, max_components=self.max_components)
        return part, time.thread_time() - t0

    def add_leaf(self, part: "PCAModel | ScatterSum", cpu_s: float = 0.0) -> None:
        """Fold the next chunk's partial model (from :meth:`leaf`) into the tree; calls must come in chunk order."""
        self.chunk_cpu_s += cpu_s
        self.peak_components = max(self.peak_components, partial_components(part))
        self._tree.add(part)
        self.n_chunks += 1

    def add(self, X: np.ndarray) -> None:
        """Model one chunk of rows and fold it into the tree."""
        self.add_leaf(*self.leaf(X))

    def result(self, energy: float) -> PCAModel:
        """The merged model truncated to ``energy`` of the total variance."""
        if self.n_chunks == 0:
            raise ValueError("no data was added")
        root = self._tree.result()
        t0 = time.thread_time()
        model = finish_partial(self._load(root), merge_energy=self.merge_energy, max_components=self.max_components)
        self.merge_cpu_s += time.thread_time() - t0
        self._release(root)
        self.peak_components = max(self.peak_components, model.n_components)
        return model.truncate(energy=energy)


# --------------------------------------------------------------------------------------
# the build
# --------------------------------------------------------------------------------------


class ShapeRows:
    """The landmarks of the used frames, from which every node's points and shape parameters of any rows
    are computed when they are needed (nothing per frame is held but the corpus's own landmark array).

    Parameters
    ----------
    landmarks : (F, 68, 2) landmarks of every corpus frame (the corpus's array; not copied).
    used_idx : (N,) corpus frame of each used frame ("row").
    """

    def __init__(self, landmarks: np.ndarray, used_idx: np.ndarray) -> None:
        self.landmarks, self.used_idx = landmarks, np.asarray(used_idx)

    @property
    def n_rows(self) -> int:
        return int(self.used_idx.size)

    def node_points(self, node: NodeSpec, rows) -> np.ndarray:
        """(n, P, 2) float64 points of ``node`` in used frames ``rows`` (a slice or an index array)."""
        return node.points(np.asarray(self.landmarks[self.used_idx[rows]], dtype=np.float64))

    def blocks(self, size: int):
        """Slices of consecutive rows, ``size`` at a time, covering every used frame."""
        return (slice(a, min(a + size, self.n_rows)) for a in range(0, self.n_rows, size))


#: rows of node points and shape parameters computed at once (bounds their float64 temporaries)
SHAPE_BLOCK = 1000


@dataclass
class _NodeState:
    spec: NodeSpec
    energy: float
    pdm: PointDistributionModel
    warp: PiecewiseAffineWarp
    shapes: ShapeRows
    norm_mean: np.ndarray | None = None
    streams: dict[str, StreamingPCA] = field(default_factory=dict)
    lut_writer: LUTValueWriter | None = None
    lut_range: tuple[np.ndarray, np.ndarray] | None = None
    alpha: np.ndarray | None = None
    beta: np.ndarray | None = None
    sampler: object = None
    stream_cpu_s: dict | None = None  # per channel, CPU seconds of the chunk PCAs and merges (single process)

    def points(self, rows) -> np.ndarray:
        """(n, P, 2) float32 sampling points of used frames ``rows`` (a slice or an index array)."""
        return self.shapes.node_points(self.spec, rows).astype(np.float32)

    def shape_params(self, rows) -> tuple[np.ndarray, np.ndarray]:
        """``(b_x, pose)`` (float64) of used frames ``rows``: the shape model's encoding of their points."""
        return self.pdm.encode_many(self.shapes.node_points(self.spec, rows))


def _iter_used(corpus: Corpus, used_idx: np.ndarray, wanted: np.ndarray | None = None):
    """Yield (row, frame_index, frame) for used frames (or the subset ``wanted`` of them), decoding sequentially."""
    rows = np.arange(used_idx.size) if wanted is None else np.asarray(wanted)
    if rows.size == 0:
        return
    frames = used_idx[rows]
    pos = 0
    for i, frame in enumerate(corpus.iter_frames(int(frames[0]), int(frames[-1]) + 1), start=int(frames[0])):
        if i == frames[pos]:
            yield int(rows[pos]), i, frame
            pos += 1
            if pos == frames.size:
                return


def _texture_chunks(corpus: Corpus, used_idx: np.ndarray, states: dict, chunk: int, *, desc: str,
                    progress: bool):
    """Decode the used frames once, sampling every node's YIQ texture into chunk buffers.

    Yields ``(bufs, n_rows, first_row)`` each time ``chunk`` rows (or the last, shorter run) are in
    ``bufs`` (per node a ``(chunk, pixels, 3)`` float32 array), decoded one chunk ahead in a background
    thread (:func:`_decoded_chunks`); ``bufs`` is reused once the caller asks for the next chunk.
    """
    def new_buffers() -> dict:
        return {name: np.empty((chunk, st.warp.n_pixels, 3), dtype=np.float32) for name, st in states.items()}

    points = _PointBlocks(states, chunk)

    def fill(bufs: dict, k: int, row: int, frame: np.ndarray) -> None:
        _sample_nodes(states, frame, points.at(row), bufs, k)

    return _decoded_chunks(corpus, used_idx, chunk, new_buffers=new_buffers, fill=fill, desc=desc, progress=progress)


class _PointBlocks:
    """Every node's sampling points of consecutive used frames, computed ``block`` rows at a time from the
    landmarks as a sequential reader reaches them (one block held, not the whole corpus's)."""

    def __init__(self, states: dict, block: int) -> None:
        self.states, self.block = states, int(block)
        self._first, self._points = 0, None

    def at(self, row: int) -> dict[str, np.ndarray]:
        """``{node: (P, 2) points}`` of used frame ``row``."""
        first = self._first
        if self._points is None or not first <= row < first + self.block:
            self._first = first = row
            rows = slice(row, row + self.block)
            self._points = {name: st.points(rows) for name, st in self.states.items()}
        return {name: pts[row - first] for name, pts in self._points.items()}


def _sample_nodes(states: dict, frame: np.ndarray, points: dict[str, np.ndarray], into: dict, k: int) -> None:
    """Every node's YIQ texture of one frame (its points ``points[node]``) into slot ``k`` of ``into[node]``
    (a uint8 frame is sampled as it is: the same values as :func:`~hierface.hierarchy.node.frame_to_float`'s)."""
    f = np.ascontiguousarray(frame)
    for name, st in states.items():
        into[name][k] = st.sampler.sample(f, points[name])


def _frame_blocks(corpus: Corpus, used_idx: np.ndarray, block: int, *, desc: str, progress: bool):
    """Decode the used frames once into blocks of ``block`` raw frames.

    Yields ``(frames, n_rows, first_row)``, ``frames`` a ``(block, H, W, 3)`` array (the frames' own
    dtype) whose first ``n_rows`` rows are used frames ``first_row ..``, decoded one block ahead in a
    background thread (:func:`_decoded_chunks`), so the caller can sample a block in several threads
    while the next one is decoded. Two blocks are held at once: choose ``block`` with
    :func:`raw_block_rows` to bound their bytes.
    """
    def new_buffers() -> dict:
        return {}  # allocated at the first frame (size and dtype from the video)

    def fill(bufs: dict, k: int, row: int, frame: np.ndarray) -> None:
        if "frames" not in bufs:
            bufs["frames"] = np.empty((block,) + frame.shape, dtype=frame.dtype)
        bufs["frames"][k] = frame

    for bufs, n_rows, first_row in _decoded_chunks(corpus, used_idx, block, new_buffers=new_buffers, fill=fill,
                                                   desc=desc, progress=progress):
        yield bufs["frames"], n_rows, first_row


#: bytes of decoded raw frames in one of the encoding pass's two alternating blocks: a 1080p corpus
#: holds 20 frames rather than 500 (3.1 GB)
RAW_BLOCK_BYTES = 64 << 20


def raw_block_rows(frame_bytes: int, run: int, budget: int | None = None) -> int:
    """Raw frames per decoded block: the largest divisor of ``run`` (the encoding run, so every run is
    filled by whole blocks) whose frames fit in ``budget`` bytes (default :data:`RAW_BLOCK_BYTES`); at
    least 1."""
    budget = RAW_BLOCK_BYTES if budget is None else budget
    run, fit = int(run), max(1, int(budget) // max(1, int(frame_bytes)))
    return max(d for d in range(1, run + 1) if run % d == 0 and d <= fit)


def _decoded_chunks(corpus: Corpus, used_idx: np.ndarray, chunk: int, *, new_buffers, fill, desc: str,
                    progress: bool):
    """Decode the used frames sequentially in a background thread, one chunk ahead of the caller.

    ``new_buffers()`` makes one buffer set; ``fill(bufs, k, row, frame)`` puts used frame ``row`` into
    slot ``k`` of a set. Yields ``(bufs, n_rows, first_row)`` each time ``chunk`` rows (or the last,
    shorter run) are filled. Two buffer sets alternate, so the caller's work on one chunk overlaps the
    decoding of the next; ``bufs`` is reused once the caller asks for the next chunk. An error in the
    decoder is raised in the caller; a caller that stops (or fails) stops the decoder.
    """
    sets = [new_buffers() for _ in range(2)]
    free: queue.Queue = queue.Queue()
    full: queue.Queue = queue.Queue()
    for i in range(len(sets)):
        free.put(i)
    stop = threading.Event()

    def take_free() -> int | None:
        while not stop.is_set():
            try:
                return free.get(timeout=0.1)
            except queue.Empty:
                continue
        return None

    def produce() -> None:
        try:
            idx = take_free()
            k = first = 0
            for row, _i, frame in _progress(_iter_used(corpus, used_idx), total=len(used_idx), desc=desc,
                                            enabled=progress):
                if idx is None or stop.is_set():
                    return
                fill(sets[idx], k, row, frame)
                k += 1
                if k == chunk:
                    full.put((idx, k, first))
                    first += k
                    k = 0
                    idx = take_free()
            if k and idx is not None:
                full.put((idx, k, first))
            full.put(None)
        except BaseException as exc:  # handed to the consumer
            full.put(exc)

    worker = threading.Thread(target=produce, name=f"hierface-{desc}", daemon=True)
    worker.start()
    try:
        while True:
            item = full.get()
            if item is None:
                return
            if isinstance(item, BaseException):
                raise item
            idx, n_rows, first_row = item
            yield sets[idx], n_rows, first_row
            free.put(idx)
    finally:
        stop.set()
        worker.join()


def _sample_subset(corpus: Corpus, states: dict, used_idx: np.ndarray, rows: np.ndarray, *, parts: int,
                   progress: bool) -> dict[str, np.ndarray]:
    """Every node's (len(rows), pixels, 3) textures of the used frames ``rows`` (sorted), decoded in
    ``parts`` threads, each decoding its own consecutive run of ``rows`` (the same values as one pass)."""
    out = {name: np.empty((rows.size, st.warp.n_pixels, 3), dtype=np.float32) for name, st in states.items()}
    points = {name: st.points(rows) for name, st in states.items()}
    bar = _progress(range(rows.size), total=rows.size, desc="subsample", enabled=progress)
    lock = threading.Lock()

    def run(span: np.ndarray) -> None:
        if span.size == 0:
            return
        for j, (row, _i, frame) in zip(span, _iter_used(corpus, used_idx, rows[span])):
            _sample_nodes(states, frame, {name: pts[j] for name, pts in points.items()}, out, j)
            if progress:
                with lock:
                    bar.update(1)

    spans = np.array_split(np.arange(rows.size), min(parts, rows.size))
    if len(spans) == 1:
        run(spans[0])
    else:
        with ThreadPoolExecutor(max_workers=len(spans)) as pool:
            list(pool.map(run, spans))
    if progress:
        bar.close()
    return out


def _progress(iterable, *, total: int, desc: str, enabled: bool):
    if not enabled:
        return iterable
    from hierface.progress import progress_bar

    return progress_bar(iterable, total=total, desc=desc, unit="frame", leave=False)


def channel_data(B: np.ndarray, ch: str, norm_mean: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """What channel ``ch`` of a node models, from a chunk of (n, pixels, 3) YIQ textures.

    ``glm``: the photometrically normalised Y (and each row's ``alpha, beta``); ``lum``/``hue``/``sat``:
    raw Y, I, Q (``None`` for alpha and beta).
    """
    if ch == "glm":
        return normalise_texture(B[:, :, 0].astype(np.float64), norm_mean)
    return B[:, :, {"lum": 0, "hue": 1, "sat": 2}[ch]], None, None


class _CountDown:
    """A latch: :meth:`wait` returns once :meth:`count_down` has been called ``n`` times."""

    def __init__(self, n: int) -> None:
        self._left = int(n)
        self._cond = threading.Condition()

    def count_down(self) -> None:
        with self._cond:
            self._left -= 1
            if self._left <= 0:
                self._cond.notify_all()

    def wait(self) -> None:
        with self._cond:
            self._cond.wait_for(lambda: self._left <= 0)


def _texture_pass_local(corpus: Corpus, states: dict, used_idx: np.ndarray, settings: TrainSettings, out: Path,
                        children: list[str], cs: int, *, jobs: int, progress: bool):
    """Pass 3 in this process: one sequential decode; per chunk the (node, channel) chunk models in ``jobs``
    threads, each folded into its fixed merge tree, the merges overlapping the next chunk's models.
    Returns per node the final models and peak sizes."""
    from hierface.hierarchy.model import LUT_DIR

    n_used = used_idx.size
    spill = out / SPILL_DIR
    for name, st in states.items():
        st.streams = {ch: StreamingPCA(merge_energy=settings.merge_energy, max_components=settings.max_components,
                                       spill_dir=spill / f"{name}.{ch}", exact=exact_channel(st.warp.n_pixels))
                      for ch in CHANNELS}
        st.alpha = np.empty(n_used)
        st.beta = np.empty(n_used)
        if name in children:
            lo, sc = st.lut_range
            st.lut_writer = LUTValueWriter(out / LUT_DIR / f"{name}.values.npy", n_used, st.warp.n_pixels, lo, sc)
    pool = ThreadPoolExecutor(max_workers=max(1, jobs)) if jobs > 1 else None
    # the (node, channel) streams, biggest first so the threads finish together
    tasks = sorted(((name, ch) for name in states for ch in CHANNELS), key=lambda t: -states[t[0]].warp.n_pixels)
    #: per stream, the job that adds its latest chunk (the next chunk's job adds after it)
    previous: dict[tuple[str, str], Future] = {}

    def rows(task: tuple[str, str], bufs: dict, n_rows: int, first_row: int) -> np.ndarray:
        """The chunk's rows of one (node, channel) stream (the normalised Y's ``alpha, beta`` stored)."""
        name, ch = task
        st = states[name]
        X, a, b = channel_data(bufs[name][:n_rows], ch, st.norm_mean)
        if a is not None:
            st.alpha[first_row:first_row + n_rows] = a
            st.beta[first_row:first_row + n_rows] = b
        return X

    def job(task: tuple[str, str], bufs: dict, n_rows: int, first_row: int, read: "_CountDown",
            before: "Future | None") -> None:
        stream = states[task[0]].streams[task[1]]
        try:
            part, cpu_s = stream.leaf(rows(task, bufs, n_rows, first_row))  # the buffers are not read after this
        finally:
            read.count_down()
        if before is not None:
            before.result()  # the stream's previous chunk is in its tree (or its error is raised here too)
        stream.add_leaf(part, cpu_s)

    def flush(bufs: dict, n_rows: int, first_row: int) -> None:
        """Start the chunk's (node, channel) jobs and return once they have all read the chunk's buffers.

        A job's slow part, the merges its chunk completes, then runs on while the next chunk's jobs
        start: no barrier between chunks (the per-stream order is kept by waiting on the stream's previous
        job; jobs start in submission order, so that job is already running or done)."""
        if pool is None:
            for task in tasks:
                states[task[0]].streams[task[1]].add(rows(task, bufs, n_rows, first_row))
            return
        read = _CountDown(len(tasks))
        for task in tasks:
            previous[task] = pool.submit(job, task, bufs, n_rows, first_row, read, previous.get(task))
        read.wait()
        failed = [f for f in previous.values() if f.done() and f.exception() is not None]
        if failed:
            raise failed[0].exception()

    try:
        for bufs, n_rows, first_row in _texture_chunks(corpus, used_idx, states, cs, desc="textures",
                                                       progress=progress):
            for name in children:
                states[name].lut_writer.write_block(first_row, bufs[name][:n_rows, :, 1:])
            flush(bufs, n_rows, first_row)
        for f in previous.values():
            f.result()
        for st in states.values():
            if st.lut_writer is not None:
                st.lut_writer.close()
        # the trees' last merges (up to log2(chunks) per stream), the streams in the pool
        done = (pool.map if pool is not None else map)(lambda t: states[t[0]].streams[t[1]].result(1.0), tasks)
        finals: dict[str, dict] = {name: {} for name in states}
        for (name, ch), model in zip(tasks, done):
            finals[name][ch] = model
    except BaseException:
        if pool is not None:  # queued jobs cancelled, running ones finished before the tables are aborted
            pool.shutdown(wait=True, cancel_futures=True)
        for st in states.values():
            if st.lut_writer is not None:
                st.lut_writer.abort()
        raise
    finally:
        if pool is not None:
            pool.shutdown()
    peaks = {name: {ch: st.streams[ch].peak_components for ch in CHANNELS} for name, st in states.items()}
    for st in states.values():
        st.stream_cpu_s = {ch: {"chunks": round(st.streams[ch].chunk_cpu_s, 2),
                                "merges": round(st.streams[ch].merge_cpu_s, 2)} for ch in CHANNELS}
        st.streams = {}
    return finals, peaks


class _ParamFiles:
    """The per-frame parameter files of the model being trained (``params/NODE.KIND.npy``, float32).

    Rows of used frames are written chunk by chunk; rows of unused frames are NaN.
    """

    def __init__(self, out: Path, n_frames: int, used_idx: np.ndarray) -> None:
        self.out, self.n_frames, self.used_idx = out, n_frames, used_idx
        self._writers: dict[str, object] = {}

    def writer(self, key: str, width: int | None):
        from hierface.hierarchy.model import PARAMS_DTYPE, param_path
        from hierface.io.rowfile import NpyRowWriter

        if key not in self._writers:
            shape = (self.n_frames,) if width is None else (self.n_frames, int(width))
            self._writers[key] = NpyRowWriter(param_path(self.out, key), shape, PARAMS_DTYPE)
        return self._writers[key]

    def write(self, key: str, first_row: int, values: np.ndarray) -> None:
        """Rows ``first_row ..`` of the used frames."""
        values = np.asarray(values)
        w = self.writer(key, None if values.ndim == 1 else values.shape[1])
        w.write_row_indices(self.used_idx[first_row:first_row + values.shape[0]], values)

    def read(self, key: str, first_row: int, n_rows: int) -> np.ndarray:
        """Rows ``first_row ..`` (of the used frames) read back from the unfinished file."""
        w = self._writers[key]
        w.flush()
        frames = self.used_idx[first_row:first_row + n_rows]
        a, b = int(frames[0]), int(frames[-1]) + 1
        with open(w.tmp, "rb") as fh:
            fh.seek(w.offset + a * w.row_bytes)
            block = np.fromfile(fh, dtype=w.dtype, count=(b - a) * w.row_bytes // w.dtype.itemsize)
        return block.reshape((b - a,) + w.shape[1:])[frames - a]

    def close(self) -> None:
        """NaN rows for the unused frames, ``used`` itself, and every file renamed into place."""
        from hierface.hierarchy.model import PARAMS_DIR, _write_param_files

        unused = np.setdiff1d(np.arange(self.n_frames), self.used_idx)
        for w in self._writers.values():
            w.write_row_indices(unused, np.full((unused.size,) + w.shape[1:], np.nan, dtype=w.dtype))
            w.close()
        used = np.zeros(self.n_frames, dtype=bool)
        used[self.used_idx] = True
        _write_param_files(self.out, {"used": used})
        log.debug("wrote %d parameter files into %s", len(self._writers) + 1, self.out / PARAMS_DIR)

    def abort(self) -> None:
        for w in self._writers.values():
            w.abort()


#: frames decoded, sampled and encoded at once in the encoding pass (bounds the raw-frame buffers and the
#: float64 temporaries)
_ENCODE_ROWS = 250


class TextureCoder:
    """Pass 4's arithmetic for one node's textures, without files or state: what a cluster worker needs.

    Holds the node's texture models' means, their bases as float32 (the projections run in float32,
    half the time of float64; the weights are stored as float32) and the shape weight ``r``.
    :meth:`encode` turns a block of sampled YIQ textures and the same frames' shape parameters into
    the four texture weights, the block's share of the appearance scatter of ``[r b_x; b_g]`` and,
    for a node with a look-up table, each frame's residual and colour score.
    """

    def __init__(self, md: dict, r: float, *, lut: bool) -> None:
        glm = md["glm"]
        self.r, self.lut = float(r), bool(lut)
        self.norm_mean = np.asarray(glm.mean_texture_, dtype=np.float64)
        pcas = {ch: (md[ch].pca_ if ch == "glm" else md[ch]) for ch in CHANNELS}
        self.means = {ch: pcas[ch].mean_ for ch in CHANNELS}
        self.bases = {ch: np.ascontiguousarray(pcas[ch].components_.T, dtype=np.float32) for ch in CHANNELS}
        self.hue_sd, self.sat_sd = md["hue"].std_, md["sat"].std_

    def _project(self, ch: str, X: np.ndarray) -> np.ndarray:
        """``(x - mean) P`` of channel ``ch`` (float32 product, float64 result)."""
        D = (np.asarray(X, dtype=np.float64) - self.means[ch]).astype(np.float32)
        return (D @ self.bases[ch]).astype(np.float64)

    def encode(self, B: np.ndarray, b_x: np.ndarray) -> tuple[dict, np.ndarray, np.ndarray | None,
                                                              np.ndarray | None]:
        """``(weights, scatter, res2, colour_z)`` of textures ``B`` (n, pixels, 3) with shape parameters ``b_x``
        (n, k_x): ``weights`` maps ``b_g, b_l, b_h, b_s`` to (n, k) arrays; ``res2``/``colour_z`` are ``None``
        without a look-up table."""
        Y = B[:, :, 0].astype(np.float64)
        bg = self._project("glm", normalise_texture(Y, self.norm_mean)[0])
        bl = self._project("lum", Y)
        bh, bs = self._project("hue", B[:, :, 1]), self._project("sat", B[:, :, 2])
        res2 = colour_z = None
        if self.lut:
            D = Y - self.means["lum"]
            res2 = np.maximum(np.einsum("ij,ij->i", D, D) - np.einsum("ij,ij->i", bl, bl), 0.0)
            del D
            colour_z = colour_outlier_scores(bh, bs, self.hue_sd, self.sat_sd)
        del Y
        rows = np.hstack([self.r * b_x, bg])
        return {"b_g": bg, "b_l": bl, "b_h": bh, "b_s": bs}, rows.T @ rows, res2, colour_z


#: the weights pass 4 writes per frame for every node (the encoding tasks of a cluster write them too)
ENCODED_KINDS = ("b_g", "b_l", "b_h", "b_s")


class _NodeEncoding:
    """Pass 4 for one node: per chunk its frames' weights go to the parameter files; what stays in
    memory is the appearance scatter, and (look-up tables) each frame's residual and colour score; the
    table keys (``b_l``) are read back from the parameter file when the keys file is written."""

    def __init__(self, st: "_NodeState", md: dict, files: _ParamFiles, n_used: int, *, lut: bool) -> None:
        self.st, self.md, self.files, self.lut, self.n_used = st, md, files, lut, int(n_used)
        self.r = shape_weight(st.pdm.pca_.eigenvalues_, md["glm"].pca_.eigenvalues_)
        kx, kg = st.pdm.pca_.n_components, md["glm"].n_components
        self.scatter = np.zeros((kx + kg, kx + kg))
        rows = n_used if lut else 0  # the look-up table keys are read back from the b_l file at the end
        self.res2 = np.empty(rows)
        self.colour_z = np.empty(rows, dtype=np.float32)
        name = st.spec.name
        for kind, values in (("alpha", st.alpha), ("beta", st.beta)):
            files.write(f"{name}.{kind}", 0, values)
        for rows in st.shapes.blocks(SHAPE_BLOCK):  # recomputed from the landmarks, block by block
            b_x, pose = st.shape_params(rows)
            files.write(f"{name}.b_x", rows.start, b_x)
            files.write(f"{name}.pose", rows.start, pose)
        self.coder = TextureCoder(md, self.r, lut=lut)
        self._buf: np.ndarray | None = None

    def open_weight_files(self) -> dict[str, tuple[str, tuple[int, ...]]]:
        """Create this node's weight files now (for tasks elsewhere to write rows into): ``{kind: (path, shape)}``."""
        widths = {"b_g": self.md["glm"].n_components, "b_l": self.md["lum"].n_components,
                  "b_h": self.md["hue"].n_components, "b_s": self.md["sat"].n_components}
        out = {}
        for kind in ENCODED_KINDS:
            w = self.files.writer(f"{self.st.spec.name}.{kind}", widths[kind])
            w.flush()
            out[kind] = (str(w.path), w.shape)
        return out

    def sample_frames(self, frames: np.ndarray, first_row: int, run_first: int) -> None:
        """Sample this node's textures of a block of raw frames (used frames ``first_row ..``) into its
        run buffer, whose row 0 is used frame ``run_first`` (the nodes of one block run in different
        threads, each into its own buffer)."""
        n, at = frames.shape[0], first_row - run_first
        if self._buf is None:
            self._buf = np.empty((_ENCODE_ROWS, self.st.warp.n_pixels, 3), dtype=np.float32)
        if at < 0 or at + n > self._buf.shape[0]:
            raise ValueError(f"rows {first_row}..{first_row + n} fall outside the run from {run_first}")
        B, sampler = self._buf[at:at + n], self.st.sampler
        pts = self.st.points(slice(first_row, first_row + n))
        for k in range(n):
            B[k] = sampler.sample(frames[k], pts[k])

    def encode_run(self, run_first: int, n: int) -> None:
        """Encode the ``n`` rows sampled into the run buffer (used frames ``run_first ..``)."""
        rows = slice(run_first, run_first + n)
        self._encode_rows(self._buf[:n], run_first, self.st.shape_params(rows)[0])

    def _encode_rows(self, B: np.ndarray, first_row: int, b_x: np.ndarray) -> None:
        name = self.st.spec.name
        weights, scatter, res2, colour_z = self.coder.encode(B, b_x)
        for kind in ENCODED_KINDS:
            self.files.write(f"{name}.{kind}", first_row, weights[kind])
        self.add_scatter(scatter)
        if self.lut:
            self.put_rows(first_row, res2, colour_z)

    def add_scatter(self, scatter: np.ndarray) -> None:
        """Fold in a block's share of the appearance scatter (encoded here or by a task elsewhere)."""
        self.scatter += scatter

    def put_rows(self, first_row: int, res2: np.ndarray, colour_z: np.ndarray) -> None:
        """The residuals and colour scores of used frames ``first_row ..`` (a node with a look-up table)."""
        sl = slice(first_row, first_row + res2.shape[0])
        self.res2[sl], self.colour_z[sl] = res2, colour_z

    def appearance_model(self, energy: float) -> AppearanceModel:
        return AppearanceModel.from_scatter(self.scatter, self.n_used, shape_weight_r=self.r,
                                            shape_pca=self.st.pdm.pca_, texture_pca=self.md["glm"].pca_,
                                            energy=energy)

    def lut_keys(self, chunk: int) -> RowBlocks:
        """The look-up table keys (every used frame's ``b_l``), read back from the parameter file block by block."""
        name, n = self.st.spec.name, self.n_used
        blocks = lambda: (self.files.read(f"{name}.b_l", first, min(chunk, n - first))  # noqa: E731
                          for first in range(0, n, chunk))
        return RowBlocks((n, self.md["lum"].n_components), np.float32, blocks)

    def write_c(self, app: AppearanceModel, chunk: int) -> None:
        name = self.st.spec.name
        for rows in self.st.shapes.blocks(chunk):
            bx = self.st.shape_params(rows)[0]
            bg = self.files.read(f"{name}.b_g", rows.start, bx.shape[0]).astype(np.float64)
            self.files.write(f"{name}.c", rows.start, app.encode(bx, bg))


def _encode_locally(corpus: Corpus, used_idx: np.ndarray, enc: dict, order: list[str], pool, *,
                    progress: bool) -> None:
    """Pass 4 in this process: the used frames decoded in small raw blocks (:func:`raw_block_rows`), each
    node's textures sampled into its run buffer of ``_ENCODE_ROWS`` rows, encoded when a run is full
    (the same runs as a cluster's tasks, so the same float32 products); nodes in ``pool``'s threads."""
    w, h = corpus.frame_size
    block = raw_block_rows(w * h * 3, _ENCODE_ROWS)
    run_first = filled = 0

    def encode_run() -> None:
        list(pool.map(lambda name: enc[name].encode_run(run_first, filled), order))

    for frames, n_rows, first_row in _frame_blocks(corpus, used_idx, block, desc="encoding", progress=progress):
        list(pool.map(lambda name: enc[name].sample_frames(frames[:n_rows], first_row, run_first), order))
        filled += n_rows
        if filled == _ENCODE_ROWS:
            encode_run()
            run_first, filled = run_first + filled, 0
    if filled:
        encode_run()


def shape_pass(spec: HierarchySpec, landmarks: np.ndarray, used_idx: np.ndarray,
               settings: TrainSettings) -> dict[str, "_NodeState"]:
    """Pass 1: every node's shape model (PDM) and reference frame from the landmarks of the used frames.

    Parameters
    ----------
    spec : HierarchySpec
    landmarks : (F, 68, 2) landmarks of every corpus frame (kept by reference: the nodes' points and shape
        parameters are recomputed from them, block by block, where later passes need them).
    used_idx : (N,) corpus frames to train on.
    settings : TrainSettings

    Returns
    -------
    dict
        Per node (top-down order) its training state; nothing in it grows with the number of frames.
    """
    lm = np.asarray(landmarks[used_idx], dtype=np.float64)  # the used frames; a temporary of this pass
    frame_scale = reference_scale(spec, lm, max_face_px=settings.max_face_px)
    if frame_scale < 1:
        log.info("face wider than %g px: reference frames at %.3f x the image scale", settings.max_face_px, frame_scale)
    shapes = ShapeRows(landmarks, used_idx)
    states: dict[str, _NodeState] = {}
    for node in spec.top_down():
        e = node_energy(node, settings)
        pts = node.points(lm)
        pdm = PointDistributionModel(scale=node.scale_alignment, energy=e, frame_scale=frame_scale).fit(pts)
        del pts
        warp = PiecewiseAffineWarp.from_shape(pdm.mean_shape_, margin=settings.margin)
        states[node.name] = _NodeState(node, e, pdm, warp, shapes, sampler=TextureSampler(warp))
        log.info("node %-14s shape model: %d points, %d modes; reference frame %dx%d, %d pixels",
                 node.name, node.n_points, pdm.n_components, warp.frame_shape[1], warp.frame_shape[0], warp.n_pixels)
    return states


class _PhaseClock:
    """Wall and CPU seconds (all threads of the process) of each training phase, into ``timings``:
    ``PHASE_s`` and ``PHASE_cpu_s`` (their ratio is the number of cores the phase kept busy)."""

    def __init__(self, timings: dict[str, float]) -> None:
        self.timings = timings
        self._start = self._lap = (time.perf_counter(), time.process_time())

    def lap(self, phase: str) -> None:
        now = (time.perf_counter(), time.process_time())
        self.timings[f"{phase}_s"] = now[0] - self._lap[0]
        self.timings[f"{phase}_cpu_s"] = now[1] - self._lap[1]
        self._lap = now

    def total(self) -> None:
        self.timings["total_s"] = time.perf_counter() - self._start[0]
        self.timings["total_cpu_s"] = time.process_time() - self._start[1]


def train_hierarchy(
    corpus: Corpus | str | os.PathLike,
    spec: HierarchySpec,
    out: str | os.PathLike,
    *,
    settings: TrainSettings | None = None,
    jobs: int = 1,
    progress: bool = False,
    client=None,
):
    """Build and save every node of ``spec`` from ``corpus`` into the model directory ``out``.

    Parameters
    ----------
    corpus : Corpus or its directory
    spec : HierarchySpec
    out : model directory (created; existing hierarchy files in it are replaced)
    settings : TrainSettings, optional
    jobs : int
        Threads for the per-chunk PCAs (numpy releases the GIL).
    progress : bool
        progress on stderr (a bar on a terminal, a line every 30 s in a log).
    client : dask.distributed.Client or hierface.cluster.dask_run.SYNC, optional
        Run the texture pass's chunk PCAs and merges on this cluster (same chunks, same merge
        tree, so the same model within round-off; :mod:`hierface.cluster`).

    Returns
    -------
    HierarchicalModel
        The saved model, loaded back from ``out``.
    """
    from hierface.hierarchy.model import LUT_DIR, HierarchicalModel

    settings = settings or TrainSettings()
    settings.check()
    if not isinstance(corpus, Corpus):
        corpus = Corpus(corpus)
    out = Path(out)
    timings: dict[str, float] = {}
    clock = _PhaseClock(timings)

    used = select_frames(corpus, observations=settings.observations)
    used_idx = np.flatnonzero(used)
    n_used = int(used_idx.size)
    if n_used < 3:
        raise CorpusError(f"{corpus.root}: only {n_used} frame(s) with a face; training needs at least 3")
    check_geometry(spec, np.nanmean(corpus.landmarks[used_idx], axis=0, dtype=np.float64))
    log.info("training %s on %d of %d frames (%s)", spec.name, n_used, corpus.n_frames, corpus.root)

    # ---- pass 1: shape models ------------------------------------------------------
    states = shape_pass(spec, corpus.landmarks, used_idx, settings)
    clock.lap("shape")

    # ---- pass 2: normalisation mean and LUT ranges from a seeded subsample ---------
    rng = np.random.default_rng(settings.seed)
    m = min(settings.subsample, n_used)
    sub_rows = np.sort(rng.choice(n_used, size=m, replace=False))
    sub_tex = _sample_subset(corpus, states, used_idx, sub_rows, parts=max(1, jobs), progress=progress)
    for name, st in states.items():
        _, st.norm_mean, _, _ = normalise_textures(sub_tex[name][:, :, 0].astype(np.float64))
        st.lut_range = quantisation_range(sub_tex[name][:, :, 1:])
    del sub_tex
    clock.lap("subsample")

    # ---- pass 3: streamed texture PCAs ----------------------------------------------
    children = [n.name for n in spec.nodes if n.parent is not None] if settings.luts else []
    cs = min(settings.chunk_size, n_used)
    if client is None:
        finals, peaks = _texture_pass_local(corpus, states, used_idx, settings, out, children, cs, jobs=jobs,
                                            progress=progress)
    else:
        from hierface.cluster.train_tasks import texture_pass_on_cluster

        finals, peaks = texture_pass_on_cluster(client, corpus, spec, states, used_idx, settings, out, children, cs,
                                                progress=progress)
    clock.lap("texture")

    models: dict[str, dict] = {}
    for name, st in states.items():
        glm = GreyLevelModel(energy=st.energy, normalise=True)
        glm.pca_ = finals[name]["glm"].truncate(energy=st.energy)
        glm.mean_texture_, glm.alphas_, glm.betas_ = st.norm_mean, st.alpha, st.beta
        models[name] = {"glm": glm, **{ch: finals[name][ch].truncate(energy=st.energy) for ch in CHANNELS[1:]},
                        "peak": peaks[name]}
    del finals
    shutil.rmtree(out / SPILL_DIR, ignore_errors=True)
    clock.lap("truncate")

    # ---- pass 4: encode every used frame, parameters written chunk by chunk -------------
    F = corpus.n_frames
    files = _ParamFiles(out, F, used_idx)
    try:
        enc = {name: _NodeEncoding(st, models[name], files, n_used, lut=name in children)
               for name, st in states.items()}
        # per block of raw frames, the nodes sampled and encoded in ``jobs`` threads, biggest first (numpy
        # releases the GIL); the decoding runs one block ahead
        order = sorted(states, key=lambda n: -states[n].warp.n_pixels)

        def finish(name: str) -> NodeModel:
            """The node's appearance model (from its scatter of [r b_x; b_g]), its ``c`` and its table keys."""
            st = states[name]
            app = enc[name].appearance_model(st.energy)
            enc[name].write_c(app, cs)
            if name in children:
                lo, sc = st.lut_range
                arrays = ColourLUT.key_arrays(enc[name].lut_keys(cs), enc[name].res2, used_idx, lo, sc,
                                              colour_z=enc[name].colour_z)
                write_npz(out / LUT_DIR / f"{name}.keys.npz", arrays, compress=False)  # read at every render
                if st.lut_writer is not None and st.lut_writer.clipped:
                    log.info("node %s: %d I/Q values clipped to the look-up table's range", name,
                             st.lut_writer.clipped)
            return NodeModel(st.spec, st.pdm, st.warp, models[name]["glm"], app, models[name]["lum"],
                             models[name]["hue"], models[name]["sat"])

        if client is not None:
            from hierface.cluster.train_tasks import encode_pass_on_cluster

            encode_pass_on_cluster(client, corpus, spec, states, enc, used_idx, settings, out, cs,
                                   progress=progress)
        with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
            if client is None:
                _encode_locally(corpus, used_idx, enc, order, pool, progress=progress)
            built = dict(zip(order, pool.map(finish, order)))
        nodes: dict[str, NodeModel] = {name: built[name] for name in states}  # spec order
        files.close()
    except BaseException:
        files.abort()
        raise
    clock.lap("encode")
    clock.total()

    node_info = {}
    for name, node in nodes.items():
        info = node.sizes()
        info["energy"] = states[name].energy
        info["explained"] = {
            "shape": node.pdm.pca_.explained_energy, "grey_level": node.glm.pca_.explained_energy,
            "luminance": node.luminance.explained_energy, "hue": node.hue.explained_energy,
            "saturation": node.saturation.explained_energy,
            "appearance": float(node.appearance.eigenvalues_.sum() / node.appearance.total_variance_),
        }
        info["streaming_peak_components"] = models[name]["peak"]
        if states[name].stream_cpu_s is not None:
            info["streaming_cpu_s"] = states[name].stream_cpu_s
        info["lut"] = name in children
        node_info[name] = info
        log.info("node %-14s modes: shape %d, grey-level %d, appearance %d, luminance %d, hue %d, saturation %d",
                 name, info["shape"], info["grey_level"], info["appearance"], info["luminance"], info["hue"],
                 info["saturation"])
    model = HierarchicalModel.from_parts(
        spec, nodes, None, corpus=corpus, settings=settings, node_info=node_info, timings=timings,
        n_used=n_used, root=out,
    )
    model.save(out)
    return HierarchicalModel.load(out)

