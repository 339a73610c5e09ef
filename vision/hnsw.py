"""The faiss HNSW graph over a model's unit descriptors (inner product), for `votes`
with `search: hnsw`: per frame it visits a few thousand rows instead of all of them.

It is built once per model, and when a visit is learned the next model takes the last
one's graph extended by the new visit's rows instead of building its own: a build grows
with the database (0.45 s at 43,000 rows, 14-16 s at 690,000), an extension with the
visit and the copy (0.07 and 2.1 s there; bench.learn_index).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class RowIndex:
    """The graph and, per graph id, the model row it holds (graph ids are in insertion
    order; model rows in (place, visit, heading) order, so a learned visit's rows fall
    between the others')."""

    index: Any  # faiss.IndexHNSWFlat
    rows: np.ndarray


def _key(cfg) -> tuple[str, int]:  # type: ignore[no-untyped-def]
    return ("hnsw", cfg.hnsw_m)


def row_index(model, cfg) -> RowIndex:  # type: ignore[no-untyped-def]
    """The model's graph, built on first use (`cfg` is the VoteConfig)."""
    key = _key(cfg)
    if key not in model.derived:
        import faiss

        index = faiss.IndexHNSWFlat(model.desc.shape[1], cfg.hnsw_m, faiss.METRIC_INNER_PRODUCT)
        index.hnsw.efConstruction = 2 * cfg.hnsw_m
        index.add(model.desc)
        model.derived[key] = RowIndex(index, np.arange(model.desc.shape[0], dtype=np.int64))
    built: RowIndex = model.derived[key]
    built.index.hnsw.efSearch = cfg.ef_search
    return built


def extend(old, new, cfg) -> bool:  # type: ignore[no-untyped-def]
    """Give model `new` the graph of model `old` extended by the visits only `new` holds,
    where `old` has a graph and each of its visits is in `new` with the same rows (visits
    were learned); False where not (a visit replaced, pruned again or removed: `new`
    builds its own). `old`'s graph is copied, not changed: sweeps begun on it go on."""
    import faiss

    built: RowIndex | None = old.derived.get(_key(cfg))
    if built is None:
        return False
    where = {name: v for v, name in enumerate(new.visit_names)}
    moved = np.empty(old.desc.shape[0], np.int64)  # old row -> new row
    for v, name in enumerate(old.visit_names):
        nv = where.pop(name, None)
        if nv is None:
            return False
        a, b = old.visit_rows[v]
        c, d = new.visit_rows[nv]
        if b - a != d - c or not np.array_equal(old.desc[a:b], new.desc[c:d]):
            return False
        moved[a:b] = np.arange(c, d)
    added = [np.arange(*new.visit_rows[v]) for v in sorted(where.values())]
    rows = np.concatenate(added) if added else np.zeros(0, np.int64)
    index = faiss.clone_index(built.index)
    if rows.size:
        index.add(new.desc[rows])
    new.derived[_key(cfg)] = RowIndex(index, np.concatenate([moved[built.rows], rows]))
    return True
