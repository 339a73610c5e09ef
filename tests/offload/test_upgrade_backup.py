"""The copy a migration keeps: a keypoint database of an older schema opened to write by
this offload (a real `offload db` process) is first copied whole to
`FILE.schemaN.bak`, which an offload of schema N opens, named in the one-time message; one
there already is kept; a disk without room for it refuses the migration, the file left as
it was. Also `offload db stats` saying the file's schema."""

from __future__ import annotations

import contextlib
import json
import os
import sqlite3
from pathlib import Path

import pytest

from tests.offload.conftest import run_offload
from tests.tmpfs import mounted_tmpfs
from tests.vision.conftest import old_schema_copy
from vision.schema import SCHEMA_VERSION

OLD = 3  # the schema of the lab's program before the upgrade (camera fields came in 4)
TABLES = ("places", "visits", "sets", "frames", "measured_headings")


@pytest.fixture
def old(tmp_path: Path, three_visits_file: Path) -> Path:
    """The three-visit database as a schema-3 program made it."""
    return old_schema_copy(three_visits_file, tmp_path / "places.sqlite", OLD)


def _version(path: Path) -> int:
    with contextlib.closing(sqlite3.connect(path)) as c:
        return int(c.execute("PRAGMA user_version").fetchone()[0])


def _rows(path: Path) -> dict[str, list[tuple[object, ...]]]:
    """Every row of the tables a schema-3 file has, in rowid order."""
    with contextlib.closing(sqlite3.connect(path)) as c:
        return {t: c.execute(f"SELECT * FROM {t} ORDER BY rowid").fetchall() for t in TABLES}


def _area(db: Path) -> str:
    """`offload db area` on `db` (a command that writes): its stderr, after exit 0."""
    run = run_offload("db", "area", "room1", "--area", "upstairs", "--db", db)
    assert 0 == run.returncode, run.stderr
    return run.stderr


def test_a_migration_first_keeps_the_file_as_it_was(old: Path) -> None:
    """The .schema3.bak beside it reads as schema 3 with the same rows; the file is
    migrated."""
    before = _rows(old)
    _area(old)
    bak = old.with_name("places.sqlite.schema3.bak")
    assert (OLD, before, SCHEMA_VERSION) == (_version(bak), _rows(bak), _version(old))


def test_the_copy_is_one_an_older_offload_reads(old: Path) -> None:
    """`offload db stats` of the copy: its visits, schema 3 said (read as it is)."""
    _area(old)
    bak = old.with_name("places.sqlite.schema3.bak")
    got = json.loads(run_offload("db", "stats", "--db", bak, "--json").stdout)
    assert ({"room0": ["A", "B"], "room1": ["A"]}, OLD) == (
        got["place_visits"],
        got["schema_version"],
    )
    assert OLD == _version(bak)  # stats only reads: the copy stays as it was


def test_the_one_time_message_names_the_copy(old: Path) -> None:
    """The upgrade's line on stderr says where the file as it was is kept, and the next
    command says nothing."""
    said = _area(old)
    bak = old.with_name("places.sqlite.schema3.bak")
    assert (
        f"The file as it was is kept in {bak} (copied before the first step). To roll back:"
        f" stop its workers and put {bak} back as {old}"
    ) in said
    assert "" == _area(old)


def test_a_copy_there_already_is_not_overwritten(old: Path) -> None:
    """A .schema3.bak from before is kept byte for byte, and the message says it may be
    older."""
    bak = old.with_name("places.sqlite.schema3.bak")
    bak.write_bytes(b"an earlier copy")
    said = _area(old)
    assert (b"an earlier copy", SCHEMA_VERSION) == (bak.read_bytes(), _version(old))
    assert f"kept in {bak} (there before this upgrade, not overwritten: it may be older)" in said


def test_a_current_or_new_file_keeps_no_copy(tmp_path: Path, three_visits_copy: Path) -> None:
    """Nothing to migrate, or a file made rather than upgraded: no .bak beside it."""
    from vision.database import KeypointDB

    _area(three_visits_copy)
    with KeypointDB(tmp_path / "new.sqlite") as db:
        assert (None, None) == (db.migrated, db.kept)
    assert [] == sorted(p.name for p in tmp_path.glob("*.bak"))


def test_a_disk_without_room_for_the_copy_refuses_the_migration(
    tmp_path: Path, three_visits_file: Path
) -> None:
    """Exit 1 naming the space the copy needs; the file as it was (schema 3, the same
    bytes), no copy nor part of one left."""
    with mounted_tmpfs(tmp_path / "disk", "size=4m") as disk:
        db = old_schema_copy(three_visits_file, disk / "places.sqlite", OLD)
        size = db.stat().st_size
        st = os.statvfs(disk)
        with open(disk / "fill", "wb") as f:  # leaves room for the -shm, not for a copy
            f.write(b"\0" * (st.f_bavail * st.f_frsize - size // 2))
        before = db.read_bytes()
        run = run_offload("db", "area", "room1", "--area", "upstairs", "--db", db)
        assert (1, before, OLD) == (run.returncode, db.read_bytes(), _version(db))
        assert (
            f"offload: error: {db}: not upgraded from schema {OLD} to {SCHEMA_VERSION}: the copy"
            f" of it as it was, {db}.schema{OLD}.bak, kept before a migration, needs "
        ) in run.stderr
        assert " MB free (df " in run.stderr, run.stderr
        assert ["fill", "places.sqlite"] == sorted(
            p.name for p in disk.iterdir() if not p.name.startswith("places.sqlite-")
        )


def test_stats_says_an_older_files_schema_and_what_the_next_write_does(old: Path) -> None:
    """Text: the schema line with this offload's and the warning; JSON: schema_version."""
    text = run_offload("db", "stats", "--db", old).stdout
    assert (
        f"keypoint database: schema {OLD} (this offload writes {SCHEMA_VERSION}: the next"
        f" command that writes migrates it, after which an offload of schema {OLD} cannot"
        " open it)\n"
    ) in text
    got = json.loads(run_offload("db", "stats", "--db", old, "--json").stdout)
    assert OLD == got["schema_version"]


def test_stats_says_a_current_files_schema(three_visits_file: Path) -> None:
    """The schema line alone, and schema_version in the JSON."""
    text = run_offload("db", "stats", "--db", three_visits_file).stdout
    got = json.loads(run_offload("db", "stats", "--db", three_visits_file, "--json").stdout)
    assert (True, SCHEMA_VERSION) == (
        f"keypoint database: schema {SCHEMA_VERSION}\n" in text,
        got["schema_version"],
    )
