"""Hierarchy specifications: the tree of sub-facial nodes, read from TOML.

A spec names its nodes, each with a parent (none for the root), the
landmarks it covers, optional *padding points* (affine combinations of
landmarks, so a node can cover the skin around its feature), *anchors*
(points whose reconstructed position is kept from the mean face, Sec. 9.1.1),
a shape *precedence* (where two nodes give the same landmark, the higher wins,
Sec. 9.1.1) and an *animation mode*: ``speech`` (driven by a SAM/HMCM),
``keyframe`` (eyes, eyebrows), or ``driven`` (a "dumb" node animated only by
its children, like the face and the lower face).

``model1`` and ``model2`` ship with the package (``hierarchy/specs``). A user
spec is any TOML file in the same format; :func:`load_spec` validates it and
says exactly what is wrong.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from hierface.errors import SpecError

N_LANDMARKS = 68
ANIMATION_MODES = ("speech", "keyframe", "driven")
BUILTIN_SPECS = ("model1", "model2")


@dataclass(frozen=True)
class PaddingPoint:
    """A derived point: ``sum(w * landmark[i])`` with weights summing to 1."""

    name: str
    indices: tuple[int, ...]
    weights: tuple[float, ...]

    def compute(self, landmarks: np.ndarray) -> np.ndarray:
        """(…, 68, 2) landmarks -> (…, 2) point."""
        return np.tensordot(np.asarray(self.weights), landmarks[..., list(self.indices), :], axes=([0], [-2]))


@dataclass(frozen=True)
class NodeSpec:
    name: str
    parent: str | None
    landmarks: tuple[int, ...]
    padding: tuple[PaddingPoint, ...] = ()
    anchors: tuple[int, ...] = ()
    precedence: int = 1
    animation: str = "driven"
    scale_alignment: bool = False
    energy: float | None = None

    @property
    def n_points(self) -> int:
        return len(self.landmarks) + len(self.padding)

    def points(self, landmarks: np.ndarray) -> np.ndarray:
        """The node's points from (…, 68, 2) landmarks: its landmarks, then its padding points."""
        landmarks = np.asarray(landmarks)
        own = landmarks[..., list(self.landmarks), :]
        if not self.padding:
            return own
        pads = np.stack([p.compute(landmarks) for p in self.padding], axis=-2)
        return np.concatenate([own, pads.astype(own.dtype)], axis=-2)


@dataclass(frozen=True)
class HierarchySpec:
    name: str
    nodes: tuple[NodeSpec, ...]
    description: str = ""
    scheme: str = "ibug68"
    unsharp_mask: bool = False
    unsharp_alpha: float = 0.1
    source: str = ""

    @property
    def root(self) -> NodeSpec:
        return next(n for n in self.nodes if n.parent is None)

    def node(self, name: str) -> NodeSpec:
        for n in self.nodes:
            if n.name == name:
                return n
        raise SpecError(f"hierarchy {self.name!r} has no node {name!r} (nodes: {', '.join(self.names)})")

    @property
    def names(self) -> list[str]:
        return [n.name for n in self.nodes]

    def children(self, name: str) -> list[NodeSpec]:
        return [n for n in self.nodes if n.parent == name]

    def top_down(self) -> list[NodeSpec]:
        """Nodes in merge order: the root, then each level of children (breadth first)."""
        order, frontier = [], [self.root]
        while frontier:
            order.extend(frontier)
            frontier = [c for n in frontier for c in self.children(n.name)]
        return order

    def depth(self, name: str) -> int:
        d, node = 0, self.node(name)
        while node.parent is not None:
            node, d = self.node(node.parent), d + 1
        return d

    def to_dict(self) -> dict:
        return {
            "name": self.name, "description": self.description, "scheme": self.scheme,
            "unsharp_mask": self.unsharp_mask, "unsharp_alpha": self.unsharp_alpha,
            "nodes": [
                {"name": n.name, "parent": n.parent, "landmarks": list(n.landmarks),
                 "padding": [{"name": p.name, "from": [[i, w] for i, w in zip(p.indices, p.weights)]} for p in n.padding],
                 "anchors": list(n.anchors), "precedence": n.precedence, "animation": n.animation,
                 "scale_alignment": n.scale_alignment, "energy": n.energy}
                for n in self.nodes
            ],
        }


# -- parsing ------------------------------------------------------------------------
def _parse_indices(values, *, where: str) -> tuple[int, ...]:
    if isinstance(values, (int, str)):
        values = [values]
    if not isinstance(values, list):
        raise SpecError(f"{where}: expected a list of landmark numbers or 'a-b' ranges, got {values!r}")
    out: list[int] = []
    for v in values:
        if isinstance(v, bool):
            raise SpecError(f"{where}: {v!r} is not a landmark number")
        if isinstance(v, int):
            out.append(v)
        elif isinstance(v, str):
            parts = v.split("-")
            try:
                if len(parts) == 1:
                    out.append(int(parts[0]))
                elif len(parts) == 2:
                    a, b = int(parts[0]), int(parts[1])
                    if b < a:
                        raise SpecError(f"{where}: range {v!r} runs backwards")
                    out.extend(range(a, b + 1))
                else:
                    raise ValueError
            except ValueError:
                raise SpecError(f"{where}: cannot read landmark reference {v!r} (use 12 or '3-9')") from None
        else:
            raise SpecError(f"{where}: {v!r} is not a landmark number")
    for i in out:
        if not 0 <= i < N_LANDMARKS:
            raise SpecError(f"{where}: unknown landmark {i} (the ibug68 scheme has landmarks 0-{N_LANDMARKS - 1})")
    if len(set(out)) != len(out):
        dup = sorted({i for i in out if out.count(i) > 1})
        raise SpecError(f"{where}: landmark(s) {dup} listed twice")
    return tuple(out)


def _parse_padding(items, *, where: str) -> tuple[PaddingPoint, ...]:
    pads = []
    for k, item in enumerate(items or []):
        w = f"{where}.padding[{k}]"
        if not isinstance(item, dict) or "from" not in item:
            raise SpecError(f"{w}: expected {{ name = \"...\", from = [[landmark, weight], ...] }}")
        pairs = item["from"]
        try:
            idx = [int(p[0]) for p in pairs]
            wts = [float(p[1]) for p in pairs]
        except (TypeError, ValueError, IndexError):
            raise SpecError(f"{w}: 'from' must be a list of [landmark, weight] pairs") from None
        _parse_indices(idx, where=w)
        if abs(sum(wts) - 1.0) > 1e-6:
            raise SpecError(f"{w}: weights sum to {sum(wts):g}; they must sum to 1 so the point moves with the face")
        pads.append(PaddingPoint(str(item.get("name", f"pad{k}")), tuple(idx), tuple(wts)))
    return tuple(pads)


def parse_spec(data: dict, *, source: str = "<spec>") -> HierarchySpec:
    """Build and validate a :class:`HierarchySpec` from parsed TOML."""
    head = data.get("hierarchy", {})
    raw_nodes = data.get("node")
    if not isinstance(raw_nodes, list) or not raw_nodes:
        raise SpecError(f"{source}: no [[node]] tables")
    nodes = []
    for k, raw in enumerate(raw_nodes):
        where = f"{source}: node {raw.get('name', k)!r}"
        if "name" not in raw:
            raise SpecError(f"{source}: [[node]] number {k + 1} has no name")
        unknown = set(raw) - {"name", "parent", "landmarks", "padding", "anchors", "precedence", "animation",
                              "scale_alignment", "energy"}
        if unknown:
            raise SpecError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
        landmarks = _parse_indices(raw.get("landmarks", []), where=f"{where}.landmarks")
        anchors = _parse_indices(raw.get("anchors", []), where=f"{where}.anchors")
        missing = [a for a in anchors if a not in landmarks]
        if missing:
            raise SpecError(f"{where}: anchor(s) {missing} are not among the node's landmarks")
        animation = raw.get("animation", "driven")
        if animation not in ANIMATION_MODES:
            raise SpecError(f"{where}: animation {animation!r} is not one of {', '.join(ANIMATION_MODES)}")
        energy = raw.get("energy")
        if energy is not None and not 0 < float(energy) <= 1:
            raise SpecError(f"{where}: energy must be in (0, 1], got {energy}")
        nodes.append(NodeSpec(
            name=str(raw["name"]), parent=raw.get("parent") or None, landmarks=landmarks,
            padding=_parse_padding(raw.get("padding"), where=where), anchors=anchors,
            precedence=int(raw.get("precedence", 1)), animation=animation,
            scale_alignment=bool(raw.get("scale_alignment", False)),
            energy=None if energy is None else float(energy),
        ))
    spec = HierarchySpec(
        name=str(head.get("name", Path(source).stem)), nodes=tuple(nodes), description=str(head.get("description", "")),
        scheme=str(head.get("scheme", "ibug68")), unsharp_mask=bool(head.get("unsharp_mask", False)),
        unsharp_alpha=float(head.get("unsharp_alpha", 0.1)), source=source,
    )
    validate(spec)
    return spec


def validate(spec: HierarchySpec) -> None:
    """Check the tree and every node; raise :class:`SpecError` saying what is wrong."""
    src = spec.source or spec.name
    if spec.scheme != "ibug68":
        raise SpecError(f"{src}: landmark scheme {spec.scheme!r} is not supported (only ibug68)")
    names = [n.name for n in spec.nodes]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise SpecError(f"{src}: node name(s) used twice: {', '.join(dup)}")
    roots = [n.name for n in spec.nodes if n.parent is None]
    if len(roots) != 1:
        raise SpecError(f"{src}: a hierarchy needs exactly one root node (no parent); found {roots or 'none'}")
    by_name = {n.name: n for n in spec.nodes}
    for n in spec.nodes:
        if n.parent is not None and n.parent not in by_name:
            raise SpecError(f"{src}: node {n.name!r} has unknown parent {n.parent!r}")
    for n in spec.nodes:  # cycles: walking up must reach the root
        seen, cur = [n.name], n
        while cur.parent is not None:
            if cur.parent in seen:
                raise SpecError(f"{src}: the parents form a cycle: {' -> '.join(seen + [cur.parent])}")
            seen.append(cur.parent)
            cur = by_name[cur.parent]
    for n in spec.nodes:
        if len(n.landmarks) + len(n.padding) < 3:
            raise SpecError(f"{src}: node {n.name!r} has {n.n_points} point(s); at least 3 are needed to triangulate")
        if n.parent is not None:
            parent = by_name[n.parent]
            outside = [i for i in n.landmarks if i not in parent.landmarks]
            if outside:
                raise SpecError(
                    f"{src}: node {n.name!r} lies outside its parent {parent.name!r}: landmark(s) {outside} "
                    f"are not in the parent's region"
                )


def check_geometry(spec: HierarchySpec, mean_landmarks: np.ndarray) -> None:
    """Checks that need a face: every node triangulates, and its points lie inside its parent's hull.

    ``mean_landmarks`` is a (68, 2) typical face (e.g. the corpus's mean shape).
    """
    from matplotlib.path import Path as MplPath
    from scipy.spatial import ConvexHull, QhullError

    for n in spec.nodes:
        pts = n.points(mean_landmarks)
        try:
            hull = ConvexHull(pts)
        except QhullError:
            raise SpecError(f"{spec.source}: node {n.name!r}: its points are collinear; they cannot be triangulated") from None
        if n.parent is None:
            continue
        ppts = spec.node(n.parent).points(mean_landmarks)
        phull = ConvexHull(ppts)
        poly = MplPath(ppts[phull.vertices])
        scale = float(np.ptp(ppts, axis=0).max())
        inside = poly.contains_points(pts, radius=0.02 * scale) | poly.contains_points(pts, radius=-0.02 * scale)
        if not inside.all():
            bad = [i for i, ok in enumerate(inside) if not ok]
            names = [str(n.landmarks[i]) if i < len(n.landmarks) else n.padding[i - len(n.landmarks)].name for i in bad]
            raise SpecError(f"{spec.source}: node {n.name!r} reaches outside its parent {n.parent!r} at point(s) {names}")
        del hull


def load_spec(name_or_path: str | os.PathLike) -> HierarchySpec:
    """A built-in spec by name (``model1``, ``model2``) or a TOML file."""
    text_source: str
    if str(name_or_path) in BUILTIN_SPECS:
        ref = resources.files("hierface.hierarchy") / "specs" / f"{name_or_path}.toml"
        text, text_source = ref.read_text(encoding="utf-8"), f"{name_or_path} (built in)"
    else:
        path = Path(name_or_path)
        if not path.exists():
            raise SpecError(f"{path}: no such hierarchy file; use model1, model2 or a .toml file")
        text, text_source = path.read_text(encoding="utf-8"), str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{text_source}: not valid TOML ({exc})") from None
    return parse_spec(data, source=text_source)
