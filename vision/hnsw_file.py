"""A model's HNSW graph kept in a file beside the database, so a worker's start reads it
instead of building it: a build takes most of a start (38 s of 41 at 958,000 rows on 2
cores), reading it 1.8 s (docs/offload.md).

The file holds the graph's links (not its vectors: they are the model's rows, about
three quarters of a flat graph's bytes), its graph-id -> model-row map and, per visit of
the model it was built for, the visit's rows and a digest of their descriptors. A model is
given the graph only where every visit of the file is in the model with the same
descriptors; the model's visits the file does not hold (learned since) are added to it,
as `vision.hnsw.extend` adds a learned visit. Anything else (a visit removed, replaced or
pruned again; another graph degree; a file damaged or of another faiss) is `stale`, and
the model builds its own.
The file is only a cache: written whole to a file of its own and renamed over the last
one (a reader sees one or the other), and never needed. `next_start` tells from its header
alone what the next start makes of it (`offload db stats`).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import secrets
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, Literal

import numpy as np
from pydantic import BaseModel

from robotd.words import counted, listed
from vision.hnsw import (
    CHUNK_ROWS,
    RowIndex,
    flat_with_room,
    give_room,
    give_storage,
    graft,
    kept_visits,
    key,
    moved_rows,
    row_index,
)

if TYPE_CHECKING:
    from vision.config import VoteConfig
    from vision.session import Model

MAGIC = b"placerec-hnsw 1\n"


def graph_path(db_path: Path) -> Path:
    """The graph file of the database at `db_path`: beside it, as SQLite's -wal is."""
    return db_path.with_name(db_path.name + "-hnsw")


def digest(desc: np.ndarray) -> str:
    """The rows' descriptors, as the file compares them (their bytes, not a tolerance)."""
    return hashlib.blake2b(np.ascontiguousarray(desc).data, digest_size=16).hexdigest()


def visit_digests(model: Model) -> Callable[[int], str]:
    """Each visit's `digest` by its index in `model`, each computed once: a start that
    reads the file and writes it again compares and writes the same ones."""

    @functools.cache
    def of(v: int) -> str:
        a, b = model.visit_rows[v]
        return digest(model.desc[a:b])

    return of


class _Summed:
    """A file read or written through faiss's callbacks, its bytes summed on the way:
    faiss refuses a link out of range, but one a bad disk turned into a link to another row
    would be read and searched."""

    def __init__(self, f: Any) -> None:
        self.f = f
        self.sum = hashlib.blake2b(digest_size=16)

    def write(self, data: bytes) -> int:
        self.sum.update(data)
        return int(self.f.write(data))

    def read(self, n: int) -> bytes:
        data = self.f.read(n)
        self.sum.update(data)
        return bytes(data)


def save(
    path: Path, model: Model, cfg: VoteConfig, digests: Callable[[int], str] | None = None
) -> None:
    """Write `model`'s graph (built or given) to `path` (`digests` its visit_digests, where
    made already); raises OSError where it cannot. The file: MAGIC, the header's length and
    JSON, then (summed) the graph-id -> row map and the graph's links, then their sum."""
    import faiss

    built: RowIndex = model.derived[key(cfg)]
    of = digests or visit_digests(model)
    header = {
        "m": cfg.hnsw_m,
        "dim": int(model.desc.shape[1]),
        "rows": int(built.rows.size),
        "visits": [
            [place, visit, int(a), int(b), of(v)]
            for v, ((place, visit), (a, b)) in enumerate(
                zip(model.visit_names, model.visit_rows, strict=True)
            )
        ],
    }
    head = json.dumps(header).encode()
    # a name of its own in the same folder (renamed over the last file: atomic), made as
    # any file is (the umask's mode: mkstemp's 0600 would keep out a worker of another user)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with tmp.open("xb") as f:
            f.write(MAGIC + struct.pack("<Q", len(head)) + head)
            body = _Summed(f)
            body.write(np.ascontiguousarray(built.rows, "<i8").tobytes())
            # the graph's links alone: its vectors are the model's rows, given back at a load
            writer = faiss.PyCallbackIOWriter(body.write)  # type: ignore[attr-defined]
            faiss.write_index(built.index, writer, faiss.IO_FLAG_SKIP_STORAGE)
            f.write(body.sum.digest())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# what a header or graph not of this program raises as it is read; faiss raises
# RuntimeError for a truncated or foreign graph
_BAD = (ValueError, KeyError, TypeError, struct.error, RuntimeError)


def _header(f: BinaryIO) -> dict[str, Any] | None:
    """The header at the start of the open file `f`, or None where it is no graph file;
    raises one of _BAD for a header cut short or damaged."""
    if f.read(len(MAGIC)) != MAGIC:
        return None
    (n,) = struct.unpack("<Q", f.read(8))
    header = json.loads(f.read(n))
    return header if isinstance(header, dict) else None


def _held(header: dict[str, Any]) -> list[tuple[tuple[str, str], int, int]]:
    """The visits the header says the graph holds, as `vision.hnsw.kept_visits` takes
    them: (place, visit), first and end row; raises one of _BAD where they are malformed."""
    return [((str(p), str(v)), int(a), int(b)) for p, v, a, b, _ in header["visits"]]


def _read(path: Path, cfg: VoteConfig, dim: int) -> tuple[dict[str, Any], np.ndarray, Any] | str:
    """The file's header, graph-id -> row map and graph (its vectors not yet given), or
    why not: "absent" or "stale" (another graph degree or size, damaged, cut short)."""
    import faiss

    try:
        f = path.open("rb")
    except FileNotFoundError:
        return "absent"
    except OSError:
        return "stale"
    with f:
        try:
            header = _header(f)
            if header is None or header["m"] != cfg.hnsw_m or header["dim"] != dim:
                return "stale"
            count = int(header["rows"])
            body = _Summed(f)
            rows = np.frombuffer(body.read(8 * count), "<i8").astype(np.int64)
            if rows.size != count:
                return "stale"
            reader = faiss.PyCallbackIOReader(body.read)  # type: ignore[attr-defined]
            index = faiss.read_index(reader, faiss.IO_FLAG_SKIP_STORAGE)
            if f.read(16) != body.sum.digest():
                return "stale"
        except _BAD:
            return "stale"
    if (
        not isinstance(index, faiss.IndexHNSWFlat)
        or index.ntotal != count
        or index.d != dim
        or index.metric_type != faiss.METRIC_INNER_PRODUCT
    ):
        return "stale"
    return header, rows, index


def load(
    path: Path, model: Model, cfg: VoteConfig, digests: Callable[[int], str] | None = None
) -> str:
    """Give `model` the graph in `path` where it fits (module docstring; `digests` as
    `save` takes it): "loaded" (as it was), "extended" (with the visits learned since),
    "absent" or "stale" (the model has no graph from it: none, or none that fits). Never
    raises for what the file holds."""

    got = _read(path, cfg, int(model.desc.shape[1]))
    if isinstance(got, str):
        return got
    header, rows, index = got
    of = digests or visit_digests(model)
    try:
        held = _held(header)
        stored = [str(d) for *_, d in header["visits"]]
    except (KeyError, ValueError, TypeError):  # a header without them, or not of five each
        return "stale"
    old = kept_visits(held, model, lambda i, nv: of(nv) == stored[i])
    if old is None:
        return "stale"
    # the file's visits tile its rows, and its map is a permutation of them
    spans = sorted((a, b) for a, b, _ in old)
    if [a for a, _ in spans] + [rows.size] != [0] + [b for _, b in spans] or not np.array_equal(
        np.sort(rows), np.arange(rows.size)
    ):
        return "stale"
    # the graph's vectors, in its ids' order, from the model rows that hold them now, in
    # memory taken once with room for the visits learned since: faiss's adds grow it by
    # copying (+100 MB at a start's peak at 488,000 rows)
    where_now = moved_rows(old, rows.size, model)[rows]
    in_order = rows.size == model.desc.shape[0] and np.array_equal(where_now, np.arange(rows.size))
    # the model's own descriptors, where they lie (no copy), where they are in its order
    if not (in_order and give_room(model.desc, index, rows.size)):
        storage, room = flat_with_room(index.d, rows.size, model.desc.shape[0])
        for a in range(0, rows.size, CHUNK_ROWS):  # each chunk gathered into its place
            b = a + CHUNK_ROWS
            np.take(model.desc, where_now[a:b], axis=0, out=room[a:b])
        give_storage(index, storage)  # the room past its rows is what graft's add fills
    index.hnsw.efConstruction = 2 * cfg.hnsw_m
    graft(RowIndex(index, rows), old, model, cfg, copy=False)
    return "loaded" if len(old) == len(model.visit_names) else "extended"


@dataclass(frozen=True)
class Attached:
    """How a model got its graph from the file: `source` is what `load` said, or "built";
    `saved` whether the file now holds this graph, `error` why it could not be written."""

    source: str
    seconds: float
    saved: bool
    error: str | None = None


def attach(path: Path, model: Model, cfg: VoteConfig) -> Attached:
    """`model`'s graph from the file at `path`, built where the file has none that fits,
    and the file written again where it did not hold this graph (OSError reported, not
    raised: a read-only folder serves as before)."""
    t0 = time.perf_counter()
    digests = visit_digests(model)
    source = load(path, model, cfg, digests)
    if source in ("absent", "stale"):
        row_index(model, cfg)
        source = "built" if source == "absent" else "rebuilt"
    if source == "loaded":
        return Attached(source, time.perf_counter() - t0, True)
    try:
        save(path, model, cfg, digests)
    except OSError as err:
        return Attached(source, time.perf_counter() - t0, False, f"{path}: {err.strerror or err}")
    return Attached(source, time.perf_counter() - t0, True)


# what the `search_graph` log event of a start says (Attached.source), or that it has none
NextStart = Literal["loaded", "extended", "built", "rebuilt", "unused"]


class GraphFile(BaseModel):
    """The graph file as `offload db stats` reports it, read from its header alone (not its
    links, no descriptor digested: stats stays quick on a large database). `next_start` is
    what the next start's `search_graph` log event should say ("loaded", "extended", "built"
    where there is no file, "rebuilt"), or "unused" (a configuration searching exactly, or
    no visits); `why` says why. A visit whose keypoints changed but not their count
    (re-extracted, pruned again), or links damaged, only the start's digests and sum find:
    it then rebuilds."""

    path: str
    bytes: int | None  # None: no file
    graph_degree: int | None
    visits: int | None  # the visits it holds
    rows: int | None
    next_start: NextStart
    why: str


@dataclass(frozen=True)
class _Head:
    m: int
    rows: int
    held: list[tuple[tuple[str, str], int, int]]  # (place, visit), first and end row
    end: int  # the header's end in the file


def _head(path: Path) -> _Head | str | None:
    """The header of the file at `path`, or why it has none; None: no file."""
    try:
        with path.open("rb") as f:
            header = _header(f)
            if header is None:
                return "not a graph file of this program"
            return _Head(int(header["m"]), int(header["rows"]), _held(header), f.tell())
    except FileNotFoundError:
        return None
    except OSError as err:
        return f"cannot be read: {err.strerror or err}"
    except _BAD:
        return "its header is damaged"


def _names(names: list[tuple[str, str]]) -> str:
    return listed([f"{p}/{v}" for p, v in names], 5)


def _verdict(
    head: _Head | str | None, size: int, visit_rows: dict[tuple[str, str], int], cfg: VoteConfig
) -> tuple[NextStart, str]:
    """What `load` and `attach` make of the file, as far as its header tells."""
    if cfg.search != "hnsw":
        return "unused", "its votes.search is exact"
    if not visit_rows:
        return "unused", "the database holds no visits"
    if head is None:
        return "built", "there is none"
    if isinstance(head, str):
        return "rebuilt", head
    if head.m != cfg.hnsw_m:
        return "rebuilt", f"its graph degree is {head.m}, votes.hnsw_m {cfg.hnsw_m}"
    if size < head.end + 8 * head.rows + 16:  # its row map and sum, the links not counted
        return "rebuilt", "cut short"
    gone = [name for name, _, _ in head.held if name not in visit_rows]
    if gone:
        return "rebuilt", f"visits removed since: {_names(gone)}"
    other = [name for name, a, b in head.held if visit_rows[name] != b - a]
    if other:
        return "rebuilt", f"visits with other keypoints now (pruned, replaced): {_names(other)}"
    new = sorted(set(visit_rows) - {name for name, _, _ in head.held})
    if new:
        return "extended", f"{counted(len(new), 'visit')} learned since: {_names(new)}"
    return "loaded", f"it holds the database's {counted(len(head.held), 'visit')}"


def next_start(path: Path, visit_rows: dict[tuple[str, str], int], cfg: VoteConfig) -> GraphFile:
    """What a start on the database whose visits hold `visit_rows` (place, visit -> model
    rows: KeypointDB.visit_keypoints), configured `cfg`, does with the graph file at
    `path` (GraphFile). Never raises for what the file holds."""
    head = _head(path)
    try:
        size: int | None = path.stat().st_size
    except OSError:
        size = None
    verdict, why = _verdict(head, size or 0, visit_rows, cfg)
    known = head if isinstance(head, _Head) else None
    return GraphFile(
        path=str(path),
        bytes=size,
        graph_degree=None if known is None else known.m,
        visits=None if known is None else len(known.held),
        rows=None if known is None else known.rows,
        next_start=verdict,
        why=why,
    )
