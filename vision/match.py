"""Threshold matching of SIFT descriptors (thesis: Euclidean distance < 0.35 between
unit-length descriptors), as small pure functions.

Three ways to find every (query, database) pair under the threshold give the same pairs:
- `plain`: the definition, float64 distances, chunked (the reference; slow).
- `blas`: one float32 matrix product (cosine > 1 - t^2/2), candidates near the threshold
  re-checked with the exact distance, so rounding can never add or drop a pair.
- `faiss`: a faiss range search over an inner-product index, re-checked the same way; it
  pays for databases of thousands of places.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

Method = Literal["auto", "plain", "blas", "faiss"]
# Margin on the cosine within which float32 products are re-checked exactly.
_EPS = 1e-4
# Above this many database keypoints `auto` uses faiss (measured: bench/results/match.json).
FAISS_MIN_KEYPOINTS = 400_000


def unit_descriptors(desc: np.ndarray) -> np.ndarray:
    """float32 rows of length 1 (OpenCV's uint8 SIFT rows have length ~512)."""
    d = np.asarray(desc, dtype=np.float32)
    norms = np.linalg.norm(d, axis=1, keepdims=True)
    norms[norms == 0] = 1.0
    return np.ascontiguousarray(d / norms)


def cos_threshold(threshold: float) -> float:
    """|a-b| < t  <=>  a.b > 1 - t^2/2, for unit vectors a, b."""
    return 1.0 - threshold * threshold / 2.0


@dataclass(frozen=True)
class Pairs:
    """All matching pairs: query keypoint index `q` with database keypoint index `d`."""

    q: np.ndarray  # int64
    d: np.ndarray  # int64
    dist: np.ndarray  # float64

    def __len__(self) -> int:
        return int(self.q.size)


def _exact(q: np.ndarray, db: np.ndarray, qi: np.ndarray, dj: np.ndarray, t: float) -> Pairs:
    diff = q[qi].astype(np.float64) - db[dj].astype(np.float64)
    dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))
    keep = dist < t
    order = np.lexsort((dj[keep], qi[keep]))
    return Pairs(
        qi[keep][order].astype(np.int64), dj[keep][order].astype(np.int64), dist[keep][order]
    )


def match_plain(q: np.ndarray, db: np.ndarray, threshold: float) -> Pairs:
    """Reference: exact float64 distance of every pair."""
    qs, ds = [], []
    db64 = db.astype(np.float64)
    for i in range(q.shape[0]):
        diff = db64 - q[i].astype(np.float64)
        dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        j = np.nonzero(dist < threshold)[0]
        qs.append(np.full(j.size, i, np.int64))
        ds.append(j.astype(np.int64))
    qi = np.concatenate(qs) if qs else np.zeros(0, np.int64)
    dj = np.concatenate(ds) if ds else np.zeros(0, np.int64)
    return _exact(q, db, qi, dj, threshold)


def match_blas(q: np.ndarray, db: np.ndarray, threshold: float, chunk: int = 65536) -> Pairs:
    """One float32 product per database chunk, candidates re-checked exactly."""
    c = cos_threshold(threshold) - _EPS
    qs, ds = [], []
    for start in range(0, db.shape[0], chunk):
        dots = q @ db[start : start + chunk].T
        i, j = np.nonzero(dots > c)
        qs.append(i)
        ds.append(j + start)
    qi = np.concatenate(qs) if qs else np.zeros(0, np.int64)
    dj = np.concatenate(ds) if ds else np.zeros(0, np.int64)
    return _exact(q, db, qi, dj, threshold)


def match_dots(q: np.ndarray, db: np.ndarray, dots: np.ndarray, threshold: float) -> Pairs:
    """The BLAS path with the products `dots` = q @ db.T already computed (the benchmark
    shares them between the unpruned database and its pruned subset)."""
    i, j = np.nonzero(dots > cos_threshold(threshold) - _EPS)
    return _exact(q, db, i.astype(np.int64), j.astype(np.int64), threshold)


def faiss_index(db: np.ndarray):  # type: ignore[no-untyped-def]
    """An exact inner-product faiss index over unit descriptors."""
    import faiss

    index = faiss.IndexFlatIP(db.shape[1])
    index.add(np.ascontiguousarray(db, dtype=np.float32))
    return index


def match_faiss(q: np.ndarray, db: np.ndarray, threshold: float, index=None) -> Pairs:  # type: ignore[no-untyped-def]
    """faiss range search (inner product > cosine threshold), re-checked exactly."""
    index = index if index is not None else faiss_index(db)
    if q.shape[0] == 0 or db.shape[0] == 0:
        return _exact(q, db, np.zeros(0, np.int64), np.zeros(0, np.int64), threshold)
    lims, _, ids = index.range_search(np.ascontiguousarray(q), cos_threshold(threshold) - _EPS)
    qi = np.repeat(np.arange(q.shape[0], dtype=np.int64), np.diff(lims).astype(np.int64))
    return _exact(q, db, qi, ids.astype(np.int64), threshold)


def match(
    q: np.ndarray, db: np.ndarray, threshold: float, method: Method = "auto", index=None
) -> Pairs:  # type: ignore[no-untyped-def]
    """Every pair (query, database keypoint) whose unit descriptors are closer than
    `threshold`. `q` and `db` are float32 unit rows (see unit_descriptors)."""
    if method == "auto":
        method = "faiss" if index is not None or db.shape[0] >= FAISS_MIN_KEYPOINTS else "blas"
    if method == "plain":
        return match_plain(q, db, threshold)
    if method == "blas":
        return match_blas(q, db, threshold)
    if method == "faiss":
        return match_faiss(q, db, threshold, index)
    raise ValueError(f"unknown match method {method!r}: expected auto, plain, blas or faiss")


def matches_per_set(
    pairs: Pairs, set_of_keypoint: np.ndarray, n_sets: int, suppress_multiple: bool = True
) -> np.ndarray:
    """m_s for every set: how many keypoints of set s the query frame matched.

    With `suppress_multiple` (default) a database keypoint counts once however many query
    keypoints match it, so m_s <= k_s; without it every pair counts (the thesis's bug, which
    gave orientation scores above 1.0)."""
    d = np.unique(pairs.d) if suppress_multiple else pairs.d
    return np.bincount(set_of_keypoint[d], minlength=n_sets).astype(np.int64)
