"""A keypoint database damaged on disk (a page overwritten, as a failing disk or a copy gone
wrong leaves it; a file cut short; its header overwritten): every statement or row read
that meets the damage is a DatabaseError naming the file, what SQLite said and what to
do, whichever command reads it; the integrity check finds damage no read meets."""

from __future__ import annotations

import re
import sqlite3
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from robotd.errors import DatabaseError
from vision.database import KeypointDB
from vision.db_file import is_damaged

from .conftest import damage

WHAT_TO_DO = (
    ": with no worker serving it, restore it from a backup or an export (`offload db "
    "import EXPORT --db NEW`), or move it aside (`offload serve` then starts an empty one)"
)


def damaged(path: Path, said: str) -> str:
    """The whole message for `path`, SQLite having said `said`, as a pattern."""
    return "^" + re.escape(f"the keypoint database {path} is damaged ({said}){WHAT_TO_DO}") + "$"


MALFORMED = "SQLite: database disk image is malformed"


@pytest.fixture
def path(three_visits_copy: Path) -> Path:
    return three_visits_copy


# a read, the table it reads and whether the damage is in its last rows' page (met when
# the rows are iterated, past the statement's first)
READS: dict[str, tuple[Callable[[KeypointDB], Any], str, bool]] = {
    "stats": (KeypointDB.stats, "sets", False),
    "sets": (KeypointDB.sets, "sets", False),
    "areas": (KeypointDB.areas, "places", False),
    "a visit's frames": (lambda db: db.visit_frames("room0", "A"), "frames", False),
    "the last frames' rows": (lambda db: db.visit_frames("room1", "A"), "frames", True),
}


@pytest.mark.parametrize("read", READS)
def test_a_read_that_meets_the_damage_names_the_file_what_sqlite_said_and_what_to_do(
    path: Path, read: str
) -> None:
    """The file opens (its schema is intact); the read of the damaged table is refused."""
    call, table, last_leaf = READS[read]
    damage(path, table, last_leaf)
    with KeypointDB(path, create=False) as db, pytest.raises(DatabaseError) as got:
        call(db)
    assert re.match(damaged(path, MALFORMED), str(got.value))
    assert isinstance(got.value.__cause__, sqlite3.DatabaseError)
    assert is_damaged(got.value)


def test_a_write_that_meets_the_damage_is_refused_and_changes_nothing(path: Path) -> None:
    """A removal whose cascade reaches the damaged frames is rolled back whole."""
    damage(path, "frames")
    with KeypointDB(path, create=False) as db:
        with pytest.raises(DatabaseError, match=damaged(path, MALFORMED)):
            db.remove(["room0/B"])
        assert [("room0", "A"), ("room0", "B"), ("room1", "A")] == db.visits()


def test_a_file_cut_short_is_damaged(path: Path) -> None:
    """A copy stopped halfway (a full disk): refused as damaged, not a traceback."""
    with path.open("r+b") as f:
        f.truncate(path.stat().st_size // 2)
    with (
        pytest.raises(DatabaseError, match=damaged(path, MALFORMED)),
        KeypointDB(path, create=False) as db,
    ):
        db.sets()


def test_an_sqlite_file_with_its_header_overwritten_is_damaged_not_foreign(path: Path) -> None:
    """Bytes over the header after SQLite's 16-byte magic: SQLite's file, damaged."""
    with path.open("r+b") as f:
        f.seek(16)
        f.write(b"\xa5" * 84)
    with pytest.raises(DatabaseError, match=damaged(path, "SQLite: file is not a database")):
        KeypointDB(path, create=False)


def test_the_integrity_check_finds_damage_no_read_met(path: Path) -> None:
    """Damaged frames: stats reads no frame and answers; the check names the page."""
    page = damage(path, "frames")
    with KeypointDB(path, create=False) as db:
        assert 3 == db.stats().visits
        with pytest.raises(DatabaseError) as got:
            db.check_intact()
    said = str(got.value)
    assert said.startswith(f"the keypoint database {path} is damaged (SQLite's integrity check: ")
    assert f"Page {page}: " in said and said.endswith(WHAT_TO_DO) and "\n" not in said


def test_an_intact_file_passes_the_integrity_check(path: Path) -> None:
    with KeypointDB(path, create=False) as db:
        db.check_intact()  # raises nothing
