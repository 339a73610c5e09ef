"""Another process holding the database: a write is refused naming the file after a short
wait, and a compaction that a reader prevents says so instead of growing the file."""

from __future__ import annotations

import contextlib
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from robotd.errors import DatabaseError
from vision.database import KeypointDB
from vision.db_file import BUSY_TIMEOUT_S

from .conftest import three_visits

_HOLD = """
import sqlite3, sys, time
c = sqlite3.connect(sys.argv[1], isolation_level=None)
for sql in sys.argv[3:]:
    c.execute(sql).fetchall()
print("held", flush=True)
time.sleep(float(sys.argv[2]))
"""


@contextlib.contextmanager
def held(path: Path, *sql: str, hold_s: float = 120.0) -> Iterator[None]:
    """Another process that ran `sql` on `path` and holds what it took for `hold_s` (or
    until the block ends)."""
    proc = subprocess.Popen(
        [sys.executable, "-c", _HOLD, str(path), str(hold_s), *sql],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        assert "held" == proc.stdout.readline().strip()
        yield
    finally:
        proc.kill()
        proc.wait(10)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("locks") / "k.sqlite"
    return three_visits(path)


@pytest.fixture
def path(tmp_path: Path, built: Path) -> Path:
    shutil.copyfile(built, tmp_path / "k.sqlite")
    return tmp_path / "k.sqlite"


def _on_disk(path: Path) -> int:
    return sum(p.stat().st_size for p in (path, path.with_name(path.name + "-wal")) if p.exists())


def test_a_write_lock_held_elsewhere_is_refused_naming_the_file_after_a_short_wait(path):
    with KeypointDB(path, create=False) as db, held(path, "BEGIN IMMEDIATE"):
        t0 = time.monotonic()
        with pytest.raises(DatabaseError, match=r"k\.sqlite is locked by another process"):
            db.set_area("open", ["room0"])
        waited = time.monotonic() - t0
    assert BUSY_TIMEOUT_S - 0.5 < waited < BUSY_TIMEOUT_S + 5
    with KeypointDB(path, create=False) as db:
        assert {} == db.areas()  # nothing was changed


def test_a_write_waits_out_a_short_writer(path):
    """A learn being stored elsewhere (well under BUSY_TIMEOUT_S) is waited for."""
    with KeypointDB(path, create=False) as db, held(path, "BEGIN IMMEDIATE", hold_s=1.0):
        assert {"room0": "open"} == db.set_area("open", ["room0"])


def test_a_write_that_does_not_wait_is_refused_at_once_and_the_next_one_waits(path):
    """`store_headings(wait_s=0)` (a worker's optional cache) is refused at once, naming
    the file and its 0 s; the connection's next write waits BUSY_TIMEOUT_S as before."""
    with KeypointDB(path, create=False) as db:
        with db._conn:  # no headings stored at 60 deg: store_headings has visits to write
            db._conn.execute("DELETE FROM measured_headings")
        with held(path, "BEGIN IMMEDIATE", hold_s=1.0):
            t0 = time.monotonic()
            with pytest.raises(DatabaseError, match=r"k\.sqlite is locked .*waited 0 s"):
                db.store_headings(60.0, wait_s=0.0)
            refused_s = time.monotonic() - t0
            area = db.set_area("open", ["room0"])  # waits the holder's 1 s out
    assert (True, {"room0": "open"}) == (refused_s < 0.5, area)


def test_a_compaction_a_reader_prevents_says_so_and_the_file_does_not_grow(path):
    """A read held across the removal keeps the log; the file is left as the removal left
    it (a VACUUM then would add a copy of the whole file to the log) and that is said."""
    with KeypointDB(path, create=False) as db:
        with held(path, "BEGIN", "SELECT count(*) FROM sets"):
            db.remove(["room0/B"])
            removed = _on_disk(path)
            with pytest.raises(DatabaseError, match=r"k\.sqlite: not compacted .*another process"):
                db.compact()
            assert removed == _on_disk(path)
        before, after = db.compact()  # the reader gone, it compacts
    assert after < before
