"""`offload db backup` as a real process: a copy of a keypoint database a worker holds open
and has just learnt into (the learn still in its write-ahead log, which a `cp` of the file
alone would leave behind) holds every visit; a new file only, nothing left where it is
refused, and a damaged file is not backed up."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.offload.conftest import run_offload
from tests.vision.conftest import damage, make_pano, sweep_frames
from vision.database import KeypointDB


@pytest.fixture
def db(three_visits_copy: Path) -> Path:
    return three_visits_copy


def test_a_backup_of_a_served_file_holds_the_learn_still_in_its_write_ahead_log(
    db: Path,
) -> None:
    with KeypointDB(db) as served:  # open, as a serving worker holds it
        served.add_visit("room2", "A", sweep_frames(make_pano(102), (160, 120)))
        wal = db.with_name(db.name + "-wal")
        assert wal.exists() and wal.stat().st_size > 0  # the learn is (partly) there
        run = run_offload("db", "backup", "--db", db, "--out", db.parent / "copy.sqlite")
        held = served.visits()
    assert (0, "") == (run.returncode, run.stderr)
    assert run.stdout.startswith(f"{db.parent / 'copy.sqlite'}: 4 visits of 3 places, ")
    with KeypointDB(db.parent / "copy.sqlite", create=False) as copy:
        assert held == copy.visits()
        assert ("room2", "A") in copy.visits()
    assert [] == list(db.parent.glob(".copy.sqlite.partial-*"))


def test_a_backup_into_a_file_or_folder_that_is_not_new_is_refused(db: Path) -> None:
    (db.parent / "old.sqlite").write_bytes(b"kept")
    exists = run_offload("db", "backup", "--db", db, "--out", db.parent / "old.sqlite")
    nowhere = run_offload("db", "backup", "--db", db, "--out", db.parent / "no" / "c.sqlite")
    assert (
        2,
        f"offload: error: {db.parent / 'old.sqlite'}: already exists (back up into a new file)\n",
    ) == (
        exists.returncode,
        exists.stderr,
    )
    assert (2, True) == (nowhere.returncode, "no folder" in nowhere.stderr)
    assert b"kept" == (db.parent / "old.sqlite").read_bytes()
    assert not (db.parent / "no").exists()


def test_a_damaged_file_is_not_backed_up(db: Path) -> None:
    """Its damage named, as for an export, and no copy written."""
    damage(db, "sets")
    run = run_offload("db", "backup", "--db", db, "--out", db.parent / "copy.sqlite")
    assert (2, True) == (run.returncode, "is damaged (SQLite's integrity check" in run.stderr)
    assert ["k.sqlite"] == sorted(p.name for p in db.parent.iterdir())
