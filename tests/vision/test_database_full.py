"""A write the file has no room for: SQLite's SQLITE_FULL, made here by capping the file
at its size (`PRAGMA max_page_count`, the same error a full disk gives; tests/offload/
test_full_disk.py fills a real one)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest

from robotd.errors import DatabaseError
from tests.vision.conftest import sweep_frames
from vision.config import preset
from vision.database import KeypointDB
from vision.db_file import Transaction, connect, is_full


def _capped(conn: sqlite3.Connection) -> None:
    pages = conn.execute("PRAGMA page_count").fetchone()[0]
    conn.execute(f"PRAGMA max_page_count = {pages}")


def test_a_full_file_mid_transaction_raises_the_full_disk_not_a_failed_rollback(
    tmp_path: Path,
) -> None:
    """SQLite rolls back itself at SQLITE_FULL: the transaction then says the disk is full,
    naming the file, instead of "cannot rollback - no transaction is active"."""
    path = tmp_path / "t.sqlite"
    conn = connect(path, read_only=False)
    conn.execute("CREATE TABLE t (x BLOB)")
    conn.execute("INSERT INTO t VALUES (zeroblob(10000))")
    _capped(conn)
    with pytest.raises(DatabaseError) as raised, Transaction(conn, path):
        for _ in range(10):
            conn.execute("INSERT INTO t VALUES (zeroblob(3000))")
    rows = conn.execute("SELECT count(*) FROM t").fetchone()[0]
    said = str(raised.value)
    assert (True, True, 1, False) == (
        is_full(raised.value),
        f"the disk holding the keypoint database {path} is full" in said,
        rows,
        conn.in_transaction,
    ), said


def test_an_error_sqlite_did_not_roll_back_goes_on_as_raised(tmp_path: Path) -> None:
    """Another error inside a transaction is raised as it was, the transaction undone."""
    path = tmp_path / "t.sqlite"
    conn = connect(path, read_only=False)
    conn.execute("CREATE TABLE t (x)")
    with pytest.raises(KeyError), Transaction(conn, path):
        conn.execute("INSERT INTO t VALUES (1)")
        raise KeyError("mine")
    assert 0 == conn.execute("SELECT count(*) FROM t").fetchone()[0]


def test_a_visit_the_file_has_no_room_for_is_refused_whole(
    tmp_path: Path, panos: dict[str, np.ndarray]
) -> None:
    """add_visit on a full file: the full disk named, no part of the visit stored, the
    file intact; with room again the same visit is stored."""
    frames = sweep_frames(panos["room0"])[::6]
    with KeypointDB(tmp_path / "db.sqlite") as db:
        db.add_visit("lab", "A", frames, config=preset("default"))
        _capped(db._conn)  # the file full at its size, as a disk full would leave it
        with pytest.raises(DatabaseError) as raised:
            db.add_visit("lab", "B", frames, config=preset("default"))
        during = (db.visits(), db._conn.execute("PRAGMA integrity_check").fetchone()[0])
        db._conn.execute("PRAGMA max_page_count = 1073741823")
        db.add_visit("lab", "B", frames, config=preset("default"))
        after = db.visits()
    assert (True, ([("lab", "A")], "ok"), [("lab", "A"), ("lab", "B")]) == (
        is_full(raised.value),
        during,
        after,
    )
