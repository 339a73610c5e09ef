"""Real images for the vision tests: synthetic panoramas drawn with OpenCV (no data files).

Each place is a seeded panorama of shapes and text; a second visit of a place is the same
panorama turned (rolled) and re-exposed with noise, as a robot put down again would see it.
Keypoint database files made of them (`three_visits`), copied into an older schema
(`old_schema_copy`), and damaged on disk (`damage`).
"""

from __future__ import annotations

import contextlib
import random
import shutil
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from hal.world.equirect import render_view


def make_pano(seed: int, width: int = 1024, height: int = 512) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.full((height, width, 3), 200, np.uint8)
    img[:] = rng.integers(60, 200, 3)
    for _ in range(160):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, width)), int(rng.integers(height // 5, 4 * height // 5))
        kind = rng.integers(0, 3)
        if kind == 0:
            cv2.rectangle(
                img,
                (x, y),
                (x + int(rng.integers(8, 60)), y + int(rng.integers(8, 60))),
                colour,
                -1,
            )
        elif kind == 1:
            cv2.circle(img, (x, y), int(rng.integers(4, 30)), colour, -1)
        else:
            cv2.putText(
                img,
                str(int(rng.integers(0, 9999))),
                (x, y),
                cv2.FONT_HERSHEY_SIMPLEX,
                float(rng.uniform(0.4, 1.2)),
                colour,
                2,
            )
    return img


def visit_of(pano: np.ndarray, turn_deg: float, seed: int) -> np.ndarray:
    """The panorama as seen by a robot put down turned by `turn_deg`, with noise."""
    shift = round(turn_deg / 360.0 * pano.shape[1])
    rng = np.random.default_rng(seed)
    out = np.roll(pano, shift, axis=1).astype(np.float32) * float(rng.uniform(0.85, 1.15))
    out += rng.normal(0, 4, out.shape)
    return np.clip(out, 0, 255).astype(np.uint8)


def sweep_frames(pano: np.ndarray, size: tuple[int, int] = (320, 240)) -> list[tuple[float, bytes]]:
    frames = []
    for h in range(0, 360, 10):
        view = render_view(pano, h, *size)
        ok, buf = cv2.imencode(".jpg", view, [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        frames.append((float(h), buf.tobytes()))
    return frames


def write_dataset(root: Path, places: dict[str, list[np.ndarray]]) -> Path:
    for place, visits in places.items():
        for vi, pano in enumerate(visits):
            d = root / place / "ABCDE"[vi]
            d.mkdir(parents=True)
            for h, data in sweep_frames(pano):
                (d / f"{int(h):03d}.jpg").write_bytes(data)
    return root


@pytest.fixture(scope="session")
def panos() -> dict[str, np.ndarray]:
    return {f"room{i}": make_pano(100 + i) for i in range(3)}


@pytest.fixture(scope="session")
def dataset(tmp_path_factory: pytest.TempPathFactory, panos: dict[str, np.ndarray]) -> Path:
    """3 places x 2 visits (B turned 37 deg), in the dataset layout."""
    root = tmp_path_factory.mktemp("dataset")
    return write_dataset(
        root, {p: [img, visit_of(img, 37.0, i)] for i, (p, img) in enumerate(panos.items())}
    )


@pytest.fixture(scope="session")
def two_rooms_file(tmp_path_factory: pytest.TempPathFactory, panos: dict[str, np.ndarray]) -> Path:
    """`two_rooms`' file, extracted once (2-3 s) and copied for each test that changes it."""
    from vision.config import preset
    from vision.database import KeypointDB

    path = tmp_path_factory.mktemp("two_rooms") / "k.sqlite"
    with KeypointDB(path) as kdb:
        for place in ("room0", "room2"):
            kdb.add_visit(place, "A", sweep_frames(panos[place]), preset("default"))
    return path


@pytest.fixture
def two_rooms(tmp_path: Path, two_rooms_file: Path) -> Iterator[Any]:
    """A keypoint database of room0/A and room2/A (`default`), room1 left to learn: its
    rows then fall between theirs."""
    from vision.database import KeypointDB

    for part in two_rooms_file.parent.glob("k.sqlite*"):  # with any -wal beside it
        shutil.copy(part, tmp_path / part.name)
    kdb = KeypointDB(tmp_path / "k.sqlite")
    yield kdb
    kdb.close()


def three_visits(path: Path) -> Path:
    """A keypoint database at `path` with room0/A, room0/B and room1/A (small frames:
    quick), for tests of the file rather than of the vision."""
    from vision.database import KeypointDB

    pano = make_pano(100)
    with KeypointDB(path) as db:
        db.add_visit("room0", "A", sweep_frames(pano, (160, 120)))
        db.add_visit("room0", "B", sweep_frames(visit_of(pano, 37.0, 1), (160, 120)))
        db.add_visit("room1", "A", sweep_frames(make_pano(101), (160, 120)))
    return path


def old_schema_copy(src: Path, dst: Path, version: int) -> Path:
    """A new file at `dst` of schema `version`, made as the program of that version made
    its files (that version's migrations run, its user_version set, WAL), holding the rows
    of the keypoint database `src` in the columns that version has."""
    from vision.schema import MIGRATIONS

    with contextlib.closing(sqlite3.connect(dst, isolation_level=None)) as c:
        c.execute("PRAGMA journal_mode=WAL")
        for sql in MIGRATIONS[:version]:
            c.executescript(sql)
        c.execute(f"PRAGMA user_version = {version}")
        c.execute("ATTACH ? AS src", (str(src),))
        tables = [r[0] for r in c.execute("SELECT name FROM main.sqlite_master WHERE type='table'")]
        for t in tables:
            cols = ", ".join(r[1] for r in c.execute(f"PRAGMA main.table_info({t})"))
            c.execute(f"INSERT INTO main.{t} ({cols}) SELECT {cols} FROM src.{t}")
        c.execute("DETACH src")
    return dst


def damage(path: Path, table: str, last_leaf: bool = False) -> int:
    """Overwrite one page of `table` in the keypoint database file `path` with random bytes
    (seeded by the table's name), as `dd if=/dev/urandom ... conv=notrunc` over it would:
    its root page, or with `last_leaf` the leaf holding its last rows (found with SQLite's
    dbstat table; the test is skipped where SQLite lacks it). Returns the page's number;
    SQLite's quick_check then finds the file damaged."""
    with contextlib.closing(sqlite3.connect(path)) as c:
        size = c.execute("PRAGMA page_size").fetchone()[0]
        if last_leaf:
            try:
                (page,) = c.execute(
                    "SELECT pageno FROM dbstat WHERE name=? AND pagetype='leaf'"
                    " ORDER BY path DESC LIMIT 1",
                    (table,),
                ).fetchone()
            except sqlite3.OperationalError as err:
                pytest.skip(f"this SQLite has no dbstat table: {err}")
        else:
            (page,) = c.execute(
                "SELECT rootpage FROM sqlite_master WHERE name=?", (table,)
            ).fetchone()
    with path.open("r+b") as f:
        f.seek((page - 1) * size)
        f.write(random.Random(table).randbytes(size))
    with contextlib.closing(sqlite3.connect(path)) as c:
        try:
            found = c.execute("PRAGMA quick_check").fetchall()
        except sqlite3.DatabaseError:  # too damaged for the check to walk
            found = []
        assert [("ok",)] != found
    return int(page)


def graph_holds_the_descriptors(model: Any) -> bool:
    """Whether `model`'s descriptors are its graph's own vectors, in its rows' order (one
    copy, read-only)."""
    import faiss

    from vision.config import preset
    from vision.hnsw import row_index

    built = row_index(model, preset("default").votes)
    storage = faiss.downcast_index(built.index.storage)
    vectors = faiss.rev_swig_ptr(storage.get_xb(), storage.ntotal * storage.d)
    return (
        np.array_equal(built.rows, np.arange(model.desc.shape[0]))
        and np.shares_memory(model.desc, vectors)
        and not model.desc.flags.writeable
    )
