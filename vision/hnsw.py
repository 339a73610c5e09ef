"""The faiss HNSW graph over a model's unit descriptors (inner product), for `votes`
with `search: hnsw`: per frame it visits a few thousand rows instead of all of them.

It is built once per model, and when a visit is learned the next model takes the last
one's graph extended by the new visit's rows instead of building its own: a build grows
with the database (0.45 s at 43,000 rows, 14-16 s at 690,000), an extension with the
visit and the copy (0.07 and 2.1 s there; bench.learn_index).

Once a model's graph holds all its rows, the graph's ids are its rows (a learned visit's,
added last, put in place) and the model's descriptors are the graph's own vectors, not a
second copy: at 488,000 rows that is 238 MB of a worker's memory (docs/offload.md). A
model made for a graph makes its descriptors in memory the graph then takes as its vectors
(`rows_for_graph`), so they are not held twice while the graph is made either.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import numpy as np

if TYPE_CHECKING:
    from vision.config import VoteConfig
    from vision.session import Model


@dataclass(frozen=True)
class RowIndex:
    """The graph and, per graph id, the model row it holds: the same number once the graph
    is its model's (`_lend`); else another model's graph (`share`)."""

    index: Any  # faiss.IndexHNSWFlat
    rows: np.ndarray
    # the graph ids searched, as a bitmap (faiss.IDSelectorBitmap's): None for all; else
    # the graph of a larger model, searched without the rows this one leaves out (`share`)
    allowed: np.ndarray | None = None

    def search(self, q: np.ndarray, k: int, ef_search: int) -> tuple[np.ndarray, np.ndarray]:
        """The `k` nearest rows' products and graph ids (-1 past the last) of each of `q`."""
        if self.allowed is None:
            return cast("tuple[np.ndarray, np.ndarray]", self.index.search(q, k))
        import faiss

        params = faiss.SearchParametersHNSW()
        params.efSearch = ef_search
        # held in a name of its own: params does not keep the selector alive
        sel = faiss.IDSelectorBitmap(self.rows.size, faiss.swig_ptr(self.allowed))
        params.sel = sel
        return cast("tuple[np.ndarray, np.ndarray]", self.index.search(q, k, params=params))


# rows copied at a time where vectors are moved or gathered: a bounded temporary (32 MB)
CHUNK_ROWS = 65536


def key(cfg: VoteConfig) -> tuple[str, int]:
    """Where a model keeps its graph (`model.derived`): one per graph degree."""
    return ("hnsw", cfg.hnsw_m)


def row_index(model: Model, cfg: VoteConfig) -> RowIndex:
    """The model's graph, built on first use (`cfg` is the VoteConfig)."""
    k = key(cfg)
    if k not in model.derived:
        import faiss

        d = model.desc.shape[1]
        index = faiss.IndexHNSWFlat(d, cfg.hnsw_m, faiss.METRIC_INNER_PRODUCT)
        empty: Any = faiss.downcast_index(index.storage)  # the storage faiss made
        if give_room(model.desc, index, 0):  # the model's descriptors, where they lie
            empty.this.acquire()  # Python's now: freed with this name
        index.hnsw.efConstruction = 2 * cfg.hnsw_m
        # with the room, faiss copies each vector onto itself (IndexFlat's memcpy, source
        # and destination the same bytes): the same graph as from a copy (a test)
        index.add(model.desc)
        _lend(model, index, np.arange(model.desc.shape[0], dtype=np.int64), cfg)
    built: RowIndex = model.derived[k]
    built.index.hnsw.efSearch = cfg.ef_search
    return built


def share(full: Model, new: Model, cfg: VoteConfig) -> None:
    """Give model `new`, whose visits are all in model `full` with the same rows (`full`
    less some visits), `full`'s graph searched only over `new`'s rows. For a check that
    leaves each visit out in turn (vision.lookalikes): one graph, where building one per
    left-out visit was most of the time (66 of 86 s over ZInD's 32 visits). The search
    passes through the left-out rows without returning them, so its neighbours are close
    to, not always the same as, those of a graph built without them."""
    built = row_index(full, cfg)
    where = {name: v for v, name in enumerate(full.visit_names)}
    kept = []  # as `moved_rows` takes them: each of new's visits where it is in `full`
    for nv, name in enumerate(new.visit_names):
        if name not in where:
            raise ValueError(f"visit {name} is not in the model whose graph is shared")
        v = where[name]
        if not _same_rows(full, v, new, nv):
            raise ValueError(f"visit {name} has other rows in the model whose graph is shared")
        a, b = full.visit_rows[v]
        kept.append((int(a), int(b), nv))
    rows = moved_rows(kept, full.desc.shape[0], new)[built.rows]
    allowed = np.packbits(rows >= 0, bitorder="little")
    new.derived[key(cfg)] = RowIndex(built.index, rows, allowed)


def extend(old: Model, new: Model, cfg: VoteConfig) -> bool:
    """Give model `new` the graph of model `old` extended by the visits only `new` holds,
    where `old` has a graph and each of its visits is in `new` with the same rows (visits
    were learned); False where not (a visit replaced, pruned again or removed: `new`
    builds its own). `old`'s graph is copied, not changed: sweeps begun on it go on."""
    built: RowIndex | None = old.derived.get(key(cfg))
    if built is None or built.allowed is not None:  # none, or a larger model's (`share`)
        return False
    rows = zip(old.visit_names, old.visit_rows, strict=True)
    held = [(name, int(a), int(b)) for name, (a, b) in rows]

    kept = kept_visits(held, new, lambda i, nv: _same_rows(old, i, new, nv))
    if kept is None:
        return False
    graft(built, kept, new, cfg, copy=True)
    return True


def _same_rows(m: Model, v: int, other: Model, ov: int) -> bool:
    """Whether visit `v` of model `m` holds the rows visit `ov` of `other` does."""
    (a, b), (c, d) = m.visit_rows[v], other.visit_rows[ov]
    return bool(np.array_equal(m.desc[a:b], other.desc[c:d]))


def kept_visits(
    held: Sequence[tuple[tuple[str, str], int, int]],
    new: Model,
    same: Callable[[int, int], bool],
) -> list[tuple[int, int, int]] | None:
    """The visits a graph holds (each its (place, visit), first and end row in the model
    the graph was built for) as `graft` takes them, each with its index in `new`: where
    every one is in `new` with as many rows and the same descriptors (`same(i, nv)`, of
    held visit i and new visit nv), else None (`new` builds its own graph)."""
    where = {name: v for v, name in enumerate(new.visit_names)}
    kept = []
    for i, (name, a, b) in enumerate(held):
        nv = where.get(name)
        if nv is None:
            return None
        c, d = new.visit_rows[nv]
        if b - a != d - c or not same(i, nv):
            return None
        kept.append((a, b, nv))
    return kept


def graft(
    built: RowIndex, kept: list[tuple[int, int, int]], new: Model, cfg: VoteConfig, copy: bool
) -> None:
    """Give model `new` the graph `built` (copied where `copy`) plus the rows of its visits
    not in `kept`: (first row, end row) of each visit the graph holds, in the rows `built`
    maps to, with that visit's index in `new`, whose rows hold the same descriptors."""

    moved = moved_rows(kept, built.rows.size, new)
    held = {nv for _, _, nv in kept}
    added = [np.arange(*new.visit_rows[v]) for v in range(len(new.visit_names)) if v not in held]
    rows = np.concatenate(added) if added else np.zeros(0, np.int64)
    ids_rows = np.concatenate([moved[built.rows], rows])  # the grown graph's, per id
    index = _copy_in_room(built.index, new.desc, ids_rows) if copy else None
    if index is not None:
        if rows.size:  # the room's last rows, the added ones moved there
            index.add(new.desc[built.rows.size :])
    else:
        index = _copy_with_room(built.index, rows.size) if copy else built.index
        if rows.size:
            index.add(new.desc[rows])
    _lend(new, index, ids_rows, cfg)


def _copy_in_room(index: Any, desc: np.ndarray, ids_rows: np.ndarray) -> Any | None:
    """A copy of graph `index` whose vectors are the memory of the grown model's
    descriptors `desc` (`rows_for_graph`'s), where the graph grown by the rows it lacks
    holds `desc`'s rows in order but for one block moved last (`ids_rows`, per id, the row
    it holds: a visit learned); else None. The rows of `desc` are put in the graph's order
    (the block moved last, the rows after it moved down), for the caller to add the last
    ones and `_lend` to put them back; `desc` reads other rows until then. Why: the
    learn's copy of the vectors was a third of its peak (1,473 MB at 685,616 rows)."""

    n, old = ids_rows.size, int(index.ntotal)
    block = _block_moved_last(ids_rows)
    if block is None or n != desc.shape[0] or _room_of(desc) is None:
        return None
    p, k = block
    if k:
        moving = desc[p : p + k].copy()
        for start in range(p + k, n, CHUNK_ROWS):  # front to back: each chunk moves down
            end = min(n, start + CHUNK_ROWS)
            desc[start - k : end - k] = desc[start:end]  # numpy copies an overlapping chunk
        desc[n - k :] = moving
    copy = _links_of(index)
    give_room(desc, copy, old)
    return copy


def _block_moved_last(ids_rows: np.ndarray) -> tuple[int, int] | None:
    """(p, k) where graph id i holds row `ids_rows[i]` in row order but for rows p..p+k-1,
    held by the last k ids (k = 0: all in order); None for any other order."""
    n = ids_rows.size
    out = np.nonzero(ids_rows != np.arange(n))[0]
    if not out.size:
        return 0, 0
    p = int(out[0])
    k = int(ids_rows[p]) - p  # the rows the block of the last ids holds, from row p on
    if k <= 0:
        return None
    expect = np.concatenate([np.arange(p), np.arange(p + k, n), np.arange(p, p + k)])
    return (p, k) if np.array_equal(ids_rows, expect) else None


def _copy_with_room(index: Any, extra: int) -> Any:
    """A copy of graph `index` whose vectors' memory already has room for `extra` rows
    more. Why: faiss grows it by reallocating, which at an add holds the old and the
    doubled buffer at once (a learn's peak at 685,616 rows: 1,699 MB, 310 of it that)."""
    import faiss

    n, d = int(index.ntotal), int(index.d)
    storage, held = flat_with_room(d, n, n + extra)
    held[:] = _vectors_of(faiss.downcast_index(index.storage), n)
    copy = _links_of(index)
    give_storage(copy, storage)
    return copy


def _links_of(index: Any) -> Any:
    """A copy of graph `index`'s links without vectors, for `give_storage` (or
    `give_room`) to give it memory of its own."""
    import faiss

    # SWIG's constructor without arguments (not in the stubs): no storage, it takes one
    copy = faiss.IndexHNSWFlat()  # type: ignore[call-arg]
    copy.d, copy.metric_type, copy.is_trained = index.d, index.metric_type, True
    copy.hnsw = index.hnsw  # SWIG assigns the struct by value: the links copied
    copy.ntotal = index.ntotal
    return copy


def rows_for_graph(n: int, d: int) -> np.ndarray:
    """A writable float32 (n, d) array whose memory is the vectors' storage a graph of
    it can take over (`row_index`, hnsw_file.load): a model's descriptors are made in it,
    so its graph does not hold them a second time while it is built (a start's peak at
    685,616 rows: 976 MB, 335 of it that). Freed with the array where no graph takes it."""
    storage, _ = flat_with_room(d, 0, n)
    return np.asarray(_Vectors(storage, storage, n, writable=True))


def give_room(desc: np.ndarray, index: Any, rows: int) -> bool:
    """Make the memory of `desc`, a `rows_for_graph` array no graph has taken, the vectors
    of graph `index`, its first `rows` filled; False (nothing done) for any other array.
    Every array made of `desc` then holds the graph, which frees the memory: a view taken
    before lives as long as the graph does, as one taken after (`_lend`)."""
    room = _room_of(desc)
    if room is None:
        return False
    storage = room.owner
    storage.ntotal = rows
    give_storage(index, storage)
    room.owner, room.taken = index, True
    return True


def _room_of(desc: np.ndarray) -> _Vectors | None:
    """The `rows_for_graph` memory that `desc` is the whole of, where no graph has it."""
    room = desc.base
    if not isinstance(room, _Vectors) or not room.writable or room.taken:
        return None
    if desc.shape != room.__array_interface__["shape"] or not desc.flags.c_contiguous:
        return None
    if desc.__array_interface__["data"][0] != room.__array_interface__["data"][0]:
        return None
    return room


def flat_with_room(d: int, n: int, room: int) -> tuple[Any, np.ndarray]:
    """An IndexFlatIP of `n` vectors whose memory is taken once for `room` (>= n): adds
    into the room do not grow it (faiss grows it by copying, the old and the doubled buffer
    at once). Returned with a writable (n, d) view of the `n`, for the caller to fill."""
    import faiss

    storage: Any = faiss.IndexFlatIP(d)  # SWIG's `this` and codes are not in faiss's stubs
    storage.codes.resize(room * d * 4)  # float32 rows: IndexFlat's codes are bytes
    storage.ntotal = n
    return storage, _vectors_of(storage, n)


def give_storage(index: Any, storage: Any) -> None:
    """Make `storage` graph `index`'s vectors, owned by the graph and freed with it."""
    index.storage = storage
    storage.this.disown()  # SWIG's ownership: Python's object no longer frees it
    index.own_fields = True


def _vectors_of(storage: Any, n: int) -> np.ndarray:
    """The first `n` vectors of an IndexFlat, as a writable (n, d) view of its memory."""
    import faiss

    return faiss.rev_swig_ptr(storage.get_xb(), n * storage.d).reshape(n, storage.d)


def _put_in_row_order(index: Any, rows: np.ndarray) -> None:
    """Renumber graph `index` so that id r holds row r (id i held `rows[i]`). A learned
    visit's rows, added last, go before the rows after them: the vectors of those are
    moved up in bounded chunks, where faiss's own renumbering copies all of them (a
    learn's peak at 685,616 rows: 1,730 MB, 335 of it that). Any other order (a start's
    older graph file) is renumbered by faiss."""
    import faiss

    n = rows.size
    order = np.empty(n, np.int64)
    order[rows] = np.arange(n)  # the new id r: the old one holding row r
    block = _block_moved_last(rows)
    if block is None:
        index.permute_entries(order)
        return
    p, k = block
    if not k:
        return
    v = _vectors_of(faiss.downcast_index(index.storage), n)
    tail = v[n - k :].copy()
    end = n - k
    while end > p:  # from the top down, so each chunk moves into rows already moved
        start = max(p, end - CHUNK_ROWS)
        v[start + k : end + k] = v[start:end]  # numpy copies an overlapping chunk first
        end = start
    v[p : p + k] = tail
    index.hnsw.permute_entries(faiss.swig_ptr(order))  # the links alone


class _Vectors:
    """The first `rows` vectors of an IndexFlat `storage` as numpy reads an array (its
    `__array_interface__`): an array made of it holds `owner` (the graph, or the storage
    itself before a graph takes it), so the vectors live as long as any view of them.
    Read-only unless `writable` (a `rows_for_graph` array, made before its graph)."""

    def __init__(self, owner: Any, storage: Any, rows: int, writable: bool = False) -> None:
        self.owner, self.writable = owner, writable
        self.taken = False  # a `rows_for_graph` array's storage given to a graph
        self.__array_interface__ = {
            "version": 3,
            "shape": (rows, storage.d),
            "typestr": "<f4",
            "data": (int(storage.get_xb()), not writable),  # SWIG's pointer, as a number
        }


def _lend(model: Model, index: Any, rows: np.ndarray, cfg: VoteConfig) -> None:
    """Make `index`, which holds every row of `model` (graph id i holding row `rows[i]`),
    the model's graph with its ids in row order, and the model's descriptors its vectors
    (the model's own array freed). Nothing may add to the graph after this: faiss would
    move its vectors. A learn adds to a copy (`extend`), a start before lending (hnsw_file)."""
    n = rows.size
    if not n:  # an empty graph has no vectors to point at
        model.derived[key(cfg)] = RowIndex(index, rows)
        return
    if not np.array_equal(rows, np.arange(n)):
        _put_in_row_order(index, rows)
    import faiss

    model.desc = np.asarray(_Vectors(index, faiss.downcast_index(index.storage), n))
    model.derived[key(cfg)] = RowIndex(index, np.arange(n, dtype=np.int64))


def moved_rows(kept: list[tuple[int, int, int]], n: int, new: Model) -> np.ndarray:
    """Per row of the model a graph was built for (`n` rows, `kept` as `graft` takes
    it), the row of model `new` that holds its descriptor; -1 for rows of visits not in
    `kept` (those `share` leaves out)."""
    moved = np.full(n, -1, np.int64)
    for a, b, nv in kept:
        c, _ = new.visit_rows[nv]
        moved[a:b] = np.arange(c, c + b - a)
    return moved
