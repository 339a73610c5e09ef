"""`offload db import` checks the database before it extracts: each dataset here has a
frame that does not decode in its last visit, so an import that extracted first would
fail naming that frame instead of the database."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.offload.conftest import run_offload
from tests.vision.conftest import damage, make_pano, sweep_frames
from tests.vision.test_database_locks import held
from vision.config import preset
from vision.database import KeypointDB

BROKEN = "room1/A/350.jpg"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """room0/A and room1/A, room1/A's last frame broken."""
    root = tmp_path_factory.mktemp("import-ds")
    for i, place in enumerate(("room0", "room1")):
        folder = root / place / "A"
        folder.mkdir(parents=True)
        for h, data in sweep_frames(make_pano(100 + i), (160, 120)):
            (folder / f"{int(h):03d}.jpg").write_bytes(data)
    (root / BROKEN).write_bytes(b"\xff\xd8 not a frame")
    return root


@pytest.fixture(scope="module")
def stored(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A database holding room0/A (the default configuration)."""
    path = tmp_path_factory.mktemp("import-db") / "k.sqlite"
    with KeypointDB(path) as db:
        db.add_visit("room0", "A", sweep_frames(make_pano(100), (160, 120)))
    return path


def test_a_file_that_is_not_a_database_is_refused_before_extracting(tmp_path, dataset):
    key = tmp_path / "robot.key"
    key.write_text("public-key = abc\n")
    run = run_offload("db", "import", dataset, "--db", key)
    assert 2 == run.returncode
    assert f"{key} is not a keypoint database (not an SQLite file)" in run.stderr
    assert "public-key = abc\n" == key.read_text()


def test_a_visit_already_stored_names_replace_and_the_remove_command(tmp_path, dataset, stored):
    db = tmp_path / "k.sqlite"
    shutil.copyfile(stored, db)
    run = run_offload("db", "import", dataset, "--db", db)
    assert 2 == run.returncode
    assert (
        f"visit room0/A is already in {db}: import with --replace to replace it, or "
        f"`offload db remove room0/A --db {db}` first"
    ) in run.stderr


def test_a_database_of_another_extraction_names_the_setting_and_the_preset(
    tmp_path, dataset, stored
):
    db = tmp_path / "k.sqlite"
    shutil.copyfile(stored, db)
    run = run_offload("db", "import", dataset, "--db", db, "--config", "thesis", "--replace")
    assert 2 == run.returncode
    assert "extract.upright is True there, False in thesis" in run.stderr
    assert "presets default and cautious extract as the file was: use --config default" in (
        run.stderr
    )


def test_a_locked_database_is_refused_before_extracting(tmp_path, dataset, stored):
    db = tmp_path / "k.sqlite"
    shutil.copyfile(stored, db)
    with held(db, "BEGIN IMMEDIATE"):
        run = run_offload("db", "import", dataset, "--db", db, "--replace")
    assert 75 == run.returncode  # busy: try again later
    assert f"{db} is locked by another process" in run.stderr


def test_a_new_file_in_a_missing_folder_is_refused_before_extracting(tmp_path, dataset):
    run = run_offload("db", "import", dataset, "--db", tmp_path / "nodir" / "k.sqlite")
    assert 2 == run.returncode
    assert f"cannot create {tmp_path}/nodir/k.sqlite: there is no folder" in run.stderr


def test_a_failed_import_into_a_new_file_leaves_no_file(tmp_path, dataset):
    run = run_offload("db", "import", dataset, "--db", tmp_path / "k.sqlite")
    assert 2 == run.returncode
    assert BROKEN.split("/")[-1] in run.stderr
    assert [] == list(tmp_path.iterdir())


def test_the_checks_pass_a_database_that_takes_the_import(tmp_path, dataset, stored):
    """With --replace the same database is written, once the frames are fixed."""
    db, ds = tmp_path / "k.sqlite", tmp_path / "ds"
    shutil.copyfile(stored, db)
    shutil.copytree(dataset, ds)
    (ds / BROKEN).write_bytes((ds / "room0" / "A" / "350.jpg").read_bytes())
    run = run_offload("db", "import", ds, "--db", db, "--replace")
    assert 0 == run.returncode, run.stderr
    with KeypointDB(db, create=False) as kdb:
        assert [("room0", "A"), ("room1", "A")] == kdb.visits()
        assert preset("default").extract == kdb.extract_config()


def test_a_damaged_database_is_refused_before_extracting(
    tmp_path: Path, dataset: Path, stored: Path
) -> None:
    """Damaged frames, which nothing read before the write would meet: the integrity check
    refuses the file before minutes of extraction, naming it and the damaged page."""
    db = tmp_path / "k.sqlite"
    shutil.copyfile(stored, db)
    page = damage(db, "frames")
    before = db.read_bytes()
    run = run_offload("db", "import", dataset, "--db", db, "--replace")
    assert 2 == run.returncode
    assert run.stderr.startswith(
        f"offload: error: the keypoint database {db} is damaged (SQLite's integrity check: "
        f"Page {page}: "
    )
    assert 1 == len(run.stderr.splitlines()) and "Traceback" not in run.stderr
    assert before == db.read_bytes()
