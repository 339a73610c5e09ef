"""Threshold matching of SIFT descriptors (thesis: Euclidean distance < 0.35 between
unit-length descriptors), as small pure functions.

Two ways to find every (query, database) pair under the threshold give the same pairs:
- `plain`: the definition, float64 distances (the reference; slow).
- `blas`: float32 matrix products (cosine > 1 - t^2/2), one block of rows at a time. A
  product clear of the threshold by the rounding margin decides its pair; only the pairs
  within the margin get the exact distance, so rounding can never add or drop a pair.
  Many query frames can be matched at once (rows one after another, `split_frames`).
(A faiss range search, decided the same way, was 5-7x slower than `blas` at 140,000 and
460,000 rows: docs/bench.md "Time". It was removed.)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, cast

import numpy as np

Method = Literal["auto", "plain", "blas"]
# Margin on the cosine around the threshold within which the exact distance decides. A
# float32 product of two unit 128-d rows is off by less than 128 * 2^-24 < 1e-5, and the
# rows' float32 norms by less than 1e-6, so outside the margin the product is never wrong.
_EPS = 1e-4
# Products per block (query rows x database rows): a block this small stays in cache and
# its memory is reused, where one product with the whole database is a fresh array of tens
# of MB per frame (with the margin's shortcut, 3.0x faster a frame: docs/bench.md "Time").
# A frame of ~60 keypoints meets ~8,000 database rows per block.
BLOCK_CELLS = 1 << 19
# Query rows per block: many frames matched at once share each database block (a taller
# product runs about twice as fast per row as one frame's).
QUERY_ROWS = 1024
# Rows normalised at a time (8 MB of float32).
UNIT_ROWS = 1 << 14


def unit_descriptors(desc: np.ndarray) -> np.ndarray:
    """float32 rows of length 1 (OpenCV's uint8 SIFT rows have length ~512), a new array.
    A model's half a million rows are one copy, divided in place a block at a time: the
    norms' squares of all of them at once would be a second (238 MB at 488,000 rows)."""
    return to_unit_length(np.array(desc, dtype=np.float32, order="C"))


def to_unit_length(d: np.ndarray) -> np.ndarray:
    """Float rows `d` divided by their lengths in place (rows of zeros left), returned."""
    for a in range(0, d.shape[0], UNIT_ROWS):
        block = d[a : a + UNIT_ROWS]
        norms = np.linalg.norm(block, axis=1, keepdims=True)
        norms[norms == 0] = 1.0
        block /= norms
    return d


def cos_threshold(threshold: float) -> float:
    """|a-b| < t  <=>  a.b > 1 - t^2/2, for unit vectors a, b."""
    return 1.0 - threshold * threshold / 2.0


@dataclass(frozen=True)
class Pairs:
    """All matching pairs, sorted: query keypoint index `q` with database keypoint `d`."""

    q: np.ndarray  # int64
    d: np.ndarray  # int64

    def __len__(self) -> int:
        return int(self.q.size)

    def swapped(self) -> Pairs:
        """The same pairs with the two sides' roles exchanged, sorted."""
        return _sorted(self.d, self.q, int(self.q.max()) + 1 if self.q.size else 0)


def _sorted(qi: np.ndarray, dj: np.ndarray, n_db: int) -> Pairs:
    """Pairs in (query, database) order; one key per pair sorts 5x faster than lexsort."""
    qi, dj = qi.astype(np.int64), dj.astype(np.int64)
    order = np.argsort(qi * max(1, n_db) + dj)
    return Pairs(qi[order], dj[order])


def _exact(q: np.ndarray, db: np.ndarray, qi: np.ndarray, dj: np.ndarray, t: float) -> np.ndarray:
    """Which of the pairs (qi, dj) are closer than `t`, by the float64 distance."""
    diff = q[qi].astype(np.float64) - db[dj].astype(np.float64)
    return cast(np.ndarray, np.sqrt(np.einsum("ij,ij->i", diff, diff)) < t)


def _decide(
    q: np.ndarray,
    db: np.ndarray,
    qi: np.ndarray,
    dj: np.ndarray,
    products: np.ndarray,
    threshold: float,
) -> Pairs:
    """The matches among candidate pairs (float32 product above the cosine threshold less
    the margin): a product above it plus the margin is a match, the rest are measured."""
    near = products <= cos_threshold(threshold) + _EPS
    keep = ~near
    keep[near] = _exact(q, db, qi[near], dj[near], threshold)
    return _sorted(qi[keep], dj[keep], db.shape[0])


def match_plain(q: np.ndarray, db: np.ndarray, threshold: float) -> Pairs:
    """Reference: exact float64 distance of every pair."""
    qs, ds = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    db64 = db.astype(np.float64)
    for i in range(q.shape[0]):
        diff = db64 - q[i].astype(np.float64)
        j = np.nonzero(np.sqrt(np.einsum("ij,ij->i", diff, diff)) < threshold)[0]
        qs.append(np.full(j.size, i, np.int64))
        ds.append(j.astype(np.int64))
    return _sorted(np.concatenate(qs), np.concatenate(ds), db.shape[0])


def _candidates(dots: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(row, column, product) of every product above the cosine threshold less the margin."""
    flat = np.flatnonzero(dots > cos_threshold(threshold) - _EPS)
    i, j = np.divmod(flat, dots.shape[1])
    return i, j, dots.ravel()[flat]


def match_blas(q: np.ndarray, db: np.ndarray, threshold: float, block: int = 0) -> Pairs:
    """float32 products of up to QUERY_ROWS query rows with `block` database rows at a
    time (0: as many as make BLOCK_CELLS products), decided by `_decide`."""
    rows = block or max(1, BLOCK_CELLS // max(1, min(q.shape[0], QUERY_ROWS)))
    qs, ds, ps = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)], [np.zeros(0, np.float32)]
    for a in range(0, q.shape[0], QUERY_ROWS):
        for b in range(0, db.shape[0], rows):
            i, j, p = _candidates(q[a : a + QUERY_ROWS] @ db[b : b + rows].T, threshold)
            qs.append(i + a)
            ds.append(j + b)
            ps.append(p)
    return _decide(q, db, np.concatenate(qs), np.concatenate(ds), np.concatenate(ps), threshold)


def split_frames(pairs: Pairs, sizes: Sequence[int]) -> list[Pairs]:
    """The pairs of query rows that are frames of `sizes` rows one after another, per
    frame (query rows counted from each frame's first)."""
    start = np.concatenate([[0], np.cumsum(sizes, dtype=np.int64)])
    cut = np.searchsorted(pairs.q, start)  # pairs are sorted by query row
    return [
        Pairs(pairs.q[cut[f] : cut[f + 1]] - start[f], pairs.d[cut[f] : cut[f + 1]])
        for f in range(len(sizes))
    ]


def match_dots(q: np.ndarray, db: np.ndarray, dots: np.ndarray, threshold: float) -> Pairs:
    """The BLAS path with the products `dots` = q @ db.T already computed (a caller may
    share them between databases)."""
    return _decide(q, db, *_candidates(dots, threshold), threshold)


def match(q: np.ndarray, db: np.ndarray, threshold: float, method: Method = "auto") -> Pairs:
    """Every pair (query, database keypoint) whose unit descriptors are closer than
    `threshold`. `q` and `db` are float32 unit rows (see unit_descriptors); `auto` is
    `blas`."""
    if method == "plain":
        return match_plain(q, db, threshold)
    if method in ("auto", "blas"):
        return match_blas(q, db, threshold)
    raise ValueError(f"unknown match method {method!r}: expected auto, plain or blas")


def matches_per_set(
    pairs: Pairs, set_of_keypoint: np.ndarray, n_sets: int, suppress_multiple: bool = True
) -> np.ndarray:
    """m_s for every set: how many keypoints of set s the query frame matched.

    With `suppress_multiple` (default) a database keypoint counts once however many query
    keypoints match it, so m_s <= k_s; without it every pair counts (the thesis's bug, which
    gave orientation scores above 1.0)."""
    d = pairs.d
    if suppress_multiple:
        d = np.sort(d)  # then the distinct ones: 15x faster than np.unique's hash table
        d = d[np.r_[True, d[1:] != d[:-1]]] if d.size else d
    return np.bincount(set_of_keypoint[d], minlength=n_sets).astype(np.int64)
