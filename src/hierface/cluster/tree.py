"""A fixed binary merge tree over ``n`` ordered leaves, and an in-order evaluator for it.

The tree depends only on the number of leaves: level 0 is the leaves ``0 .. n-1``; each
level merges neighbours ``(0, 1), (2, 3), ...`` and carries an odd last item up unchanged.
Every schedule - one process feeding leaves in order, threads, or a Dask cluster finishing
tasks in any order - performs the same merges on the same operands, so the result is the
same (Hall et al.'s eigenspace addition is not associative once models are truncated, so a
tree fixed in advance is what makes results reproducible). Depth is ``ceil(log2 n)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

__all__ = ["Merge", "merge_plan", "TreeReducer"]

T = TypeVar("T")


@dataclass(frozen=True)
class Merge:
    """One merge of the plan: items ``left`` and ``right`` become item ``out`` (ids: leaves are 0..n-1)."""

    left: int
    right: int
    out: int
    level: int


def merge_plan(n_leaves: int) -> list[Merge]:
    """The merges of the fixed tree over ``n_leaves`` leaves, in an order where inputs come first.

    The last merge's ``out`` is the root (for one leaf there are no merges and the leaf is the root).
    """
    if n_leaves < 1:
        raise ValueError(f"a merge tree needs at least one leaf, got {n_leaves}")
    level, nxt, plan, depth = list(range(n_leaves)), n_leaves, [], 0
    while len(level) > 1:
        depth += 1
        up = []
        for i in range(0, len(level) - 1, 2):
            plan.append(Merge(level[i], level[i + 1], nxt, depth))
            up.append(nxt)
            nxt += 1
        if len(level) % 2:
            up.append(level[-1])
        level = up
    return plan


class TreeReducer(Generic[T]):
    """Evaluate the fixed tree of :func:`merge_plan` while leaves arrive in order.

    A binary counter: a new leaf is pushed on a stack, and while the two top items have the
    same height they are merged; :meth:`result` merges what is left from the top down. This
    performs exactly the merges of ``merge_plan(n)``, with the same left/right operands (tested),
    without knowing ``n`` in advance, and holds at most ``ceil(log2 n) + 1`` items.

    Parameters
    ----------
    merge : ``merge(left, right) -> item``.
    release : optional ``release(item)``, called for each item once it has been merged (e.g. to
        delete its spill file).
    spill : optional ``spill(item) -> item``, called for every held item below the top of the
        stack (e.g. to write it to disk and hold its path instead).
    spill_top : bool
        Also spill the top of the stack after every :meth:`add` (nothing is held in memory between
        leaves; the next merge reads it back).
    """

    def __init__(self, merge: Callable[[T, T], T], *, release: Callable[[T], None] | None = None,
                 spill: Callable[[T], T] | None = None, spill_top: bool = False) -> None:
        self._merge = merge
        self._release = release
        self._spill = spill
        self._spill_top = spill_top
        self._stack: list[tuple[int, T]] = []
        self.n_leaves = 0

    @property
    def pending(self) -> int:
        """Items held (waiting for their merge partner)."""
        return len(self._stack)

    def _merge_top(self) -> None:
        (ha, a), (hb, b) = self._stack[-2], self._stack[-1]
        del self._stack[-2:]
        self._stack.append((max(ha, hb) + 1, self._merge(a, b)))
        if self._release is not None:
            self._release(a)
            self._release(b)

    def add(self, leaf: T) -> None:
        """Add the next leaf and run every merge of the tree that became possible."""
        self._stack.append((0, leaf))
        self.n_leaves += 1
        while len(self._stack) >= 2 and self._stack[-1][0] == self._stack[-2][0]:
            self._merge_top()
        if self._spill is not None:
            held = len(self._stack) if self._spill_top else len(self._stack) - 1
            self._stack[:held] = [(h, self._spill(x)) for h, x in self._stack[:held]]

    def result(self) -> T:
        """The root: the remaining items merged from the top of the stack down.

        The root is handed over: the reducer holds nothing afterwards (a large root is freed as soon
        as the caller drops it).
        """
        if not self._stack:
            raise ValueError("no leaves were added")
        while len(self._stack) > 1:
            self._merge_top()
        return self._stack.pop()[1]
