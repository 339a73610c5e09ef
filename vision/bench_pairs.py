"""The thesis model's matches in the benchmark, found ahead and shared.

The thesis scorer needs every pair (query keypoint, stored keypoint) closer than the
threshold. Matching each frame against each database on its own is what a worker does
(and what the benchmark times); for the rest of a run the pairs are found faster, and
exactly the same (vision.match decides every pair exactly):
- all frames of a query sweep at once, many frames per matrix product;
- once for both databases: the pruned one holds a subset of the unpruned one's rows;
- once for both directions of a pair of visits: a k-fold or leave-one-visit-out protocol
  meets visit A's frames with visit B's keypoints when A is the query, and again the other
  way round when B is.
They reach the scorer through `Sweep.add_features(pairs=...)`, as shared products reach
it through `dots=`.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from vision.extract import Features
from vision.match import Pairs, match_blas, split_frames, unit_descriptors
from vision.session import Model

Visit = tuple[str, str]


class VisitPairs:
    """Pairs between the rows of one visit (its frames' unit descriptors, in heading order)
    and another's, each pair of visits matched once: a result is held for the other
    direction only when `uses` (query visit, stored visit) says it will be asked for."""

    def __init__(
        self,
        features: dict[Visit, list[Features]],
        threshold: float,
        uses: Iterable[tuple[Visit, Visit]],
    ) -> None:
        self.frames = {
            v: [unit_descriptors(f.descriptors) for f in fs] for v, fs in features.items()
        }
        self.rows = {v: np.concatenate(u) for v, u in self.frames.items()}  # 36 frames each
        self.threshold = threshold
        self._uses = set(uses)
        self._held: dict[tuple[Visit, Visit], Pairs] = {}
        self._checked: set[Visit] = set()

    def between(self, query: Visit, stored: Visit) -> Pairs:
        """Every pair (row of `query`, row of `stored`) closer than the threshold, sorted."""
        held = self._held.pop((query, stored), None)
        if held is not None:
            return held.swapped()
        pairs = match_blas(self.rows[query], self.rows[stored], self.threshold)
        if (stored, query) in self._uses:
            self._held[(stored, query)] = pairs
        return pairs

    def sweep(self, query: Visit, model: Model) -> list[Pairs]:
        """The pairs of each frame of `query` with the rows of `model`, which holds every
        row of its visits (unpruned)."""
        qs, ds = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
        for v, (first, end) in zip(model.visit_names, model.visit_rows, strict=True):
            self._check(v, model.desc[first:end])
            pairs = self.between(query, v)
            qs.append(pairs.q)
            ds.append(pairs.d + first)
        q, d = np.concatenate(qs), np.concatenate(ds)
        order = np.argsort(q * max(1, model.desc.shape[0]) + d)
        return split_frames(Pairs(q[order], d[order]), [u.shape[0] for u in self.frames[query]])

    def _check(self, visit: Visit, model_rows: np.ndarray) -> None:
        """The pairs are exact for these rows: they must be the model's, bit for bit (a
        frame's unit rows do not depend on the rows beside them; checked once a visit)."""
        if visit not in self._checked:
            if not np.array_equal(model_rows.view(np.uint32), self.rows[visit].view(np.uint32)):
                raise ValueError(f"the model's rows of visit {visit} differ from its frames'")
            self._checked.add(visit)


def share(
    models: dict[bool, Model], base: Model, cols: dict[bool, np.ndarray], found: list[Pairs]
) -> dict[bool, list[Pairs]]:
    """Each model's share of the pairs `found` of a query sweep's frames with the unpruned
    database `base` (`cols`: the base row of each of a model's rows), per frame."""
    out = {}
    for p in models:
        row = np.full(base.desc.shape[0], -1, np.int64)
        row[cols[p]] = np.arange(cols[p].size)
        out[p] = [_kept(pairs, row) for pairs in found]
    return out


def _kept(pairs: Pairs, row: np.ndarray) -> Pairs:
    """The pairs whose database row is kept (`row` >= 0), renumbered (order is kept)."""
    keep = row[pairs.d] >= 0
    return Pairs(pairs.q[keep], row[pairs.d[keep]])
