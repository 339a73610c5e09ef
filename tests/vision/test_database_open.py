"""Opening a keypoint database: a file that is not one is refused by name and left as it
was; a new or empty file is initialised; a path that cannot hold one says why."""

from __future__ import annotations

import sqlite3

import pytest

from robotd.errors import DatabaseError
from vision.database import KeypointDB
from vision.schema import SCHEMA_VERSION


def _foreign(path, user_version=0):
    with sqlite3.connect(path) as c:
        c.execute("CREATE TABLE jobs (id INTEGER PRIMARY KEY, kind TEXT)")
        c.execute("INSERT INTO jobs(kind) VALUES ('learn')")
        c.execute(f"PRAGMA user_version = {user_version}")
    c.close()
    return path


@pytest.mark.parametrize("user_version", [0, 3])
def test_a_foreign_sqlite_file_is_refused_naming_its_tables_and_left_as_it_was(
    tmp_path, user_version
):
    """Some other program's SQLite file (a job store) is not given the keypoint schema."""
    path = _foreign(tmp_path / "foreign.sqlite", user_version)
    before = path.read_bytes()
    with pytest.raises(
        DatabaseError, match=r"foreign\.sqlite is not a keypoint database \(it holds tables jobs\)"
    ):
        KeypointDB(path, create=False)
    assert before == path.read_bytes()
    assert ["foreign.sqlite"] == sorted(p.name for p in tmp_path.iterdir())  # no -wal, -shm


def test_a_file_that_is_not_sqlite_is_refused_as_such(tmp_path):
    path = tmp_path / "robot.key"
    path.write_text("public-key = abc\n")
    with pytest.raises(
        DatabaseError, match=r"robot\.key is not a keypoint database \(not an SQLite"
    ):
        KeypointDB(path)
    assert "public-key = abc\n" == path.read_text()


@pytest.mark.parametrize("how", ["zero bytes", "no tables"])
def test_an_empty_file_is_initialised_as_a_new_one(tmp_path, how):
    path = tmp_path / "k.sqlite"
    if how == "zero bytes":
        path.touch()
    else:  # an SQLite file whose last table was dropped
        with sqlite3.connect(path) as c:
            c.execute("CREATE TABLE t (x)")
            c.execute("DROP TABLE t")
        c.close()
        assert path.stat().st_size > 0
    with KeypointDB(path, create=False) as db:
        assert 0 == db.stats().visits
    with sqlite3.connect(path) as c:
        assert SCHEMA_VERSION == c.execute("PRAGMA user_version").fetchone()[0]


def test_a_directory_is_refused_as_one(tmp_path):
    with pytest.raises(DatabaseError, match=r"is a directory, not a keypoint database file"):
        KeypointDB(tmp_path, create=False)


def test_a_missing_folder_is_named_and_nothing_is_created(tmp_path):
    path = tmp_path / "nodir" / "x.sqlite"
    with pytest.raises(
        DatabaseError, match=r"cannot create .*x\.sqlite: there is no folder .*nodir"
    ):
        KeypointDB(path)
    with pytest.raises(DatabaseError, match=r"no keypoint database at .*: there is no folder"):
        KeypointDB(path, create=False)
    assert [] == list(tmp_path.iterdir())
