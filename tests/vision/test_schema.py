"""Files of every older schema: read as they are (read_only, never migrated) with the
current schema's tables and columns, and migrated, saying from which version, by a
connection that writes."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from robotd.errors import DatabaseError
from tests.vision.conftest import old_schema_copy
from vision.database import KeypointDB
from vision.schema import ADDED, MIGRATIONS, SCHEMA_VERSION

OLDER = range(1, SCHEMA_VERSION)


def _columns(db: KeypointDB) -> dict[str, list[str]]:
    conn = db._conn  # the columns as the program's queries see them
    tables = ("meta", "places", "visits", "sets", "frames", "measured_headings")
    return {t: [r[1] for r in conn.execute(f"PRAGMA table_info({t})")] for t in tables}


def test_every_migration_says_what_it_added() -> None:
    """A new migration without its entry in ADDED would leave its files unreadable as
    they are."""
    assert len(MIGRATIONS) == len(ADDED)


@pytest.mark.parametrize("version", OLDER)
def test_an_older_file_read_as_it_is_shows_the_current_columns(
    tmp_path: Path, three_visits_file: Path, version: int
) -> None:
    """Every table a query names, with every column, the file itself unchanged."""
    old = old_schema_copy(three_visits_file, tmp_path / "old.sqlite", version)
    before = old.read_bytes()
    with KeypointDB(three_visits_file, create=False, read_only=True) as current:
        want = _columns(current)
        visits = current.visits()
    with KeypointDB(old, create=False, read_only=True) as db:
        assert (want, visits, version) == (_columns(db), db.visits(), db.schema_version())
        assert 3 == db.stats().visits
    assert before == old.read_bytes()


def test_a_file_opened_for_reading_only_refuses_a_write_naming_it(
    tmp_path: Path, three_visits_file: Path
) -> None:
    """The commands that only read cannot write by mistake: nothing changed."""
    old = old_schema_copy(three_visits_file, tmp_path / "old.sqlite", 3)
    with KeypointDB(old, create=False, read_only=True) as db:
        with pytest.raises(DatabaseError, match=r"old\.sqlite is opened for reading only"):
            db.set_area("open", ["room0"])
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            db._conn.execute("UPDATE places SET area = 'x'")  # SQLite's query_only too
    with KeypointDB(old, create=False, read_only=True) as db:
        assert (3, {}) == (db.schema_version(), db.areas())


@pytest.mark.parametrize("version", OLDER)
def test_a_connection_that_writes_migrates_an_older_file_and_says_from_which_version(
    tmp_path: Path, three_visits_file: Path, version: int
) -> None:
    """`migrated` is (version, SCHEMA_VERSION) once, None at the next open."""
    old = old_schema_copy(three_visits_file, tmp_path / "old.sqlite", version)
    with KeypointDB(old, create=False) as db:
        assert ((version, SCHEMA_VERSION), SCHEMA_VERSION) == (db.migrated, db.schema_version())
    with KeypointDB(old, create=False) as db:
        assert db.migrated is None  # once


def test_a_new_file_is_made_not_upgraded(tmp_path: Path) -> None:
    """Nothing older held it: nothing to say."""
    with KeypointDB(tmp_path / "k.sqlite") as db:
        assert (None, SCHEMA_VERSION) == (db.migrated, db.schema_version())
