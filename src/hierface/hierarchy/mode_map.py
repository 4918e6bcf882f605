"""Which appearance mode of which node carries each semantic behaviour (blink, wink, brow raise, smile).

A trained model's :class:`ModeMap` is found from its own data
(:mod:`hierface.hierarchy.semantics`) and used by the keyframe language
(:mod:`hierface.synthesis.keyframes`) to turn "close the left eye by 0.8" into
parameters. It lives with the hierarchy, below both, so the face model does not
depend on what drives it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from hierface.errors import SpecError

__all__ = ["SIDES", "ModeRef", "ModeMap", "THESIS_MODEL1_MODE_MAP"]

SIDES = ("left", "right")


@dataclass(frozen=True)
class ModeRef:
    """One appearance mode of one node, with the sign that gives a semantic direction.

    ``sign * amount`` s.d. on mode ``mode`` of node ``node`` moves the face by
    ``amount`` in the semantic direction (e.g. closes the eye by ``amount``).
    """

    node: str
    mode: int
    sign: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.node, str) or not self.node:
            raise ValueError(f"ModeRef.node must be a node name, got {self.node!r}")
        if isinstance(self.mode, bool) or int(self.mode) != self.mode or self.mode < 0:
            raise ValueError(f"ModeRef.mode must be a mode index >= 0, got {self.mode!r}")
        if float(self.sign) not in (1.0, -1.0):
            raise ValueError(f"ModeRef.sign must be +1 or -1, got {self.sign!r}")
        object.__setattr__(self, "mode", int(self.mode))
        object.__setattr__(self, "sign", float(self.sign))


@dataclass(frozen=True)
class ModeMap:
    """Which (node, mode, sign) carries each semantic behaviour of a trained model.

    Parameters
    ----------
    eye_close : {"left": ModeRef, "right": ModeRef}
        Positive amounts close the eye (used by ``blink`` and ``wink``).
    eye_widen : {"left": ModeRef, "right": ModeRef}
        Positive amounts widen the eye, negative narrow it
        (``eyes_widen`` / ``eyes_narrow``).
    brow_raise : {"left": ModeRef, "right": ModeRef}
        Positive amounts raise the eyebrow, negative lower it
        (``brow_raise`` / ``brow_lower``).
    smile : ModeRef or None
        Positive amounts smile (``smile``, on the lower-face node, Sec. 13.4).

    "left" and "right" are the speaker's own. A role may be left empty when
    the model has no such mode; a keyframe file that uses it then fails with a
    :class:`~hierface.errors.SpecError` naming the line.
    """

    eye_close: Mapping[str, ModeRef] = field(default_factory=dict)
    eye_widen: Mapping[str, ModeRef] = field(default_factory=dict)
    brow_raise: Mapping[str, ModeRef] = field(default_factory=dict)
    smile: ModeRef | None = None

    SIDED_ROLES = ("eye_close", "eye_widen", "brow_raise")

    def __post_init__(self) -> None:
        for role in self.SIDED_ROLES:
            refs = dict(getattr(self, role))
            bad = set(refs) - set(SIDES)
            if bad:
                raise ValueError(f"ModeMap.{role}: sides must be 'left'/'right', got {sorted(bad)}")
            for side, ref in refs.items():
                if not isinstance(ref, ModeRef):
                    refs[side] = _as_mode_ref(ref, where=f"ModeMap.{role}.{side}")
            object.__setattr__(self, role, refs)
        if self.smile is not None and not isinstance(self.smile, ModeRef):
            object.__setattr__(self, "smile", _as_mode_ref(self.smile, where="ModeMap.smile"))

    def lookup(self, role: str, side: str | None = None) -> ModeRef | None:
        """The mode of ``role`` (and ``side`` for sided roles), or None if the model has none."""
        if role == "smile":
            return self.smile
        return getattr(self, role).get(side)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form: ``{"eye_close": {"left": ["left_eye", 1, 1.0], ...}, "smile": [...]}``."""
        out: dict[str, Any] = {}
        for role in self.SIDED_ROLES:
            out[role] = {s: [r.node, r.mode, r.sign] for s, r in getattr(self, role).items()}
        out["smile"] = None if self.smile is None else [self.smile.node, self.smile.mode, self.smile.sign]
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, source: str = "<mode map>") -> "ModeMap":
        """Inverse of :meth:`to_dict`; entries may be ``[node, mode, sign]`` or ``{"node", "mode", "sign"}``."""
        if not isinstance(data, Mapping):
            raise SpecError(f"{source}: a mode map must be a table/object, got {type(data).__name__}")
        known = set(cls.SIDED_ROLES) | {"smile"}
        unknown = set(data) - known
        if unknown:
            raise SpecError(f"{source}: unknown mode-map role(s) {sorted(unknown)}; the roles are {sorted(known)}")
        kwargs: dict[str, Any] = {}
        try:
            for role in cls.SIDED_ROLES:
                if role in data and data[role] is not None:
                    kwargs[role] = {s: _as_mode_ref(v, where=f"{role}.{s}") for s, v in data[role].items()}
            if data.get("smile") is not None:
                kwargs["smile"] = _as_mode_ref(data["smile"], where="smile")
            return cls(**kwargs)
        except (ValueError, TypeError, AttributeError) as exc:
            raise SpecError(f"{source}: {exc}") from None


def _as_mode_ref(value: Any, *, where: str) -> ModeRef:
    if isinstance(value, ModeRef):
        return value
    if isinstance(value, Mapping):
        return ModeRef(str(value["node"]), int(value["mode"]), float(value.get("sign", 1.0)))
    if isinstance(value, Sequence) and not isinstance(value, str) and len(value) in (2, 3):
        sign = float(value[2]) if len(value) == 3 else 1.0
        return ModeRef(str(value[0]), value[1], sign)
    raise ValueError(f"{where}: expected (node, mode, sign), got {value!r}")


#: The signs reported for the thesis's own speaker and hierarchical model 1
#: (Sec. 10.2, Table 10.1): "an increase in the left eye value, or a decrease
#: in the right eye value closes the eye", the eyes' first mode widens/narrows,
#: "eyebrows are raised given a positive value for the left eyebrow, or a
#: negative value for the right". Thesis modes 1 and 2 are indices 0 and 1.
#: A new model must find its own map from its data; this is an example.
THESIS_MODEL1_MODE_MAP = ModeMap(
    eye_close={"left": ModeRef("left_eye", 1, +1.0), "right": ModeRef("right_eye", 1, -1.0)},
    eye_widen={"left": ModeRef("left_eye", 0, +1.0), "right": ModeRef("right_eye", 0, -1.0)},
    brow_raise={"left": ModeRef("left_eyebrow", 0, +1.0), "right": ModeRef("right_eyebrow", 0, -1.0)},
    smile=None,
)
