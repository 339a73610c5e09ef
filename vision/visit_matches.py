"""A sweep's matches by the stored visit they matched, for the looks the votes model makes
at one visit's matches each frame (the heading's refinement, the decision's evidence):
what a look costs grows with that visit's matches, not with every match of the sweep."""

from __future__ import annotations

import numpy as np


class VisitMatches:
    """A sweep's matches so far by visit, in frame order: each visit's query and stored
    rays, the frames' parts joined into one when asked for."""

    def __init__(self) -> None:
        self._parts: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}

    def add(self, vi: np.ndarray, b_q: np.ndarray, b_s: np.ndarray) -> None:
        """One frame's matches: visit, query ray and stored ray of each."""
        if not vi.size:
            return
        order = np.argsort(vi, kind="stable")  # stable: each visit's in the frame's order
        visits, starts = np.unique(vi[order], return_index=True)
        for v, rows in zip(visits.tolist(), np.split(order, starts[1:]), strict=True):
            self._parts.setdefault(v, []).append((b_q[rows], b_s[rows]))

    def count(self, v: int) -> int:
        return sum(q.shape[0] for q, _ in self._parts.get(v, []))

    def of(self, v: int) -> tuple[np.ndarray, np.ndarray]:
        """Visit v's query and stored rays, every frame so far ((0, 3) arrays for none)."""
        parts = self._parts.get(v)
        if not parts:
            return np.zeros((0, 3)), np.zeros((0, 3))
        if len(parts) > 1:
            # joined once: the next join copies only this and what came since
            parts[:] = [
                (np.concatenate([q for q, _ in parts]), np.concatenate([s for _, s in parts]))
            ]
        return parts[0]
