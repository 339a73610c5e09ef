"""`offload db import` of another lab's database into ours: the places both hold are said
before anything is written (the same name may be another room), and the import's areas do
not move a place already stored to another area unless `--move-areas` says so; a refused
import writes nothing."""

from __future__ import annotations

import json
import shutil
import sqlite3
from pathlib import Path

import pytest

from robotd.errors import DatabaseError
from tests.offload.conftest import run_offload
from tests.vision.conftest import make_pano, sweep_frames
from vision.config import preset
from vision.database import KeypointDB
from vision.visits import prepare_visit

SIZE = (160, 120)
SAID = "adds visits to places already stored in {db}: kitchen (A beside D): the same rooms?"


@pytest.fixture(scope="module")
def ours(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Our database: kitchen/D and bedroom/A, both in area "ground floor"."""
    path = tmp_path_factory.mktemp("ours") / "ours.sqlite"
    with KeypointDB(path) as db:
        db.add_visit("kitchen", "D", sweep_frames(make_pano(300), SIZE))
        db.add_visit("bedroom", "A", sweep_frames(make_pano(301), SIZE))
        db.set_area("ground floor", ["kitchen", "bedroom"])
    return path


def _export(root: Path, areas: dict[str, str]) -> Path:
    """Another lab's export: kitchen/A (another room) and workshop/A, with `areas`."""
    for i, place in enumerate(("kitchen", "workshop")):
        folder = root / place / "A"
        folder.mkdir(parents=True)
        for h, data in sweep_frames(make_pano(310 + i), SIZE):
            (folder / f"{int(h):03d}.jpg").write_bytes(data)
    meta = {"source": "offload db export of otherlab.sqlite", "headings": "nominal"}
    (root / "dataset.json").write_text(json.dumps({**meta, "areas": areas}))
    return root


@pytest.fixture(scope="module")
def theirs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Their export, kitchen and workshop in area "their floor"."""
    floor = {"kitchen": "their floor", "workshop": "their floor"}
    return _export(tmp_path_factory.mktemp("theirs"), floor)


def _state(path: Path) -> tuple[list[tuple[str, str]], dict[str, str]]:
    with KeypointDB(path) as db:
        return db.visits(), db.areas()


def test_an_import_moving_a_stored_place_to_another_area_is_refused_writing_nothing(
    tmp_path: Path, ours: Path, theirs: Path
) -> None:
    """Our kitchen would leave "ground floor" for "their floor": exit 2 before anything is
    extracted, naming the place, both areas and --move-areas, after saying the kitchen
    both hold; the file's rows are as they were."""
    db = tmp_path / "ours.sqlite"
    shutil.copyfile(ours, db)
    before = _state(db)
    run = run_offload("db", "import", theirs, "--db", db)
    assert (2, before) == (run.returncode, _state(db)), run.stderr
    assert SAID.format(db=db) in run.stderr
    assert (
        f"the import would move a place already stored in {db} to another area: kitchen"
        ' (in "ground floor" here, "their floor" in the import); nothing was written:'
        " import with --move-areas to move it"
    ) in run.stderr
    assert "extracted" not in run.stderr


def test_move_areas_imports_and_moves_the_stored_place(
    tmp_path: Path, ours: Path, theirs: Path
) -> None:
    """With --move-areas the import is stored, the shared kitchen said, and the kitchen in
    the import's area."""
    db = tmp_path / "ours.sqlite"
    shutil.copyfile(ours, db)
    run = run_offload("db", "import", theirs, "--db", db, "--move-areas")
    assert 0 == run.returncode, run.stderr
    assert SAID.format(db=db) in run.stderr
    visits, areas = _state(db)
    assert (
        [("bedroom", "A"), ("kitchen", "A"), ("kitchen", "D"), ("workshop", "A")],
        {"bedroom": "ground floor", "kitchen": "their floor", "workshop": "their floor"},
    ) == (visits, areas)


def test_an_import_leaving_stored_places_in_their_areas_is_stored_saying_the_shared_ones(
    tmp_path: Path, ours: Path
) -> None:
    """An export whose areas name only its new place imports without the flag, our kitchen
    kept in "ground floor", and says the kitchen both hold."""
    db = tmp_path / "ours.sqlite"
    shutil.copyfile(ours, db)
    export = _export(tmp_path / "export", {"workshop": "their floor"})
    run = run_offload("db", "import", export, "--db", db)
    assert 0 == run.returncode, run.stderr
    assert SAID.format(db=db) in run.stderr
    assert {"bedroom": "ground floor", "kitchen": "ground floor", "workshop": "their floor"} == (
        _state(db)[1]
    )


def test_write_visits_refuses_an_area_move_in_its_transaction(tmp_path: Path, ours: Path) -> None:
    """The check holds inside the write too (a place moved by another process after the
    import's first check): refused, and no visit of the import is stored."""
    db = tmp_path / "ours.sqlite"
    shutil.copyfile(ours, db)
    cfg = preset("default")
    pv = prepare_visit("workshop", "A", sweep_frames(make_pano(311), SIZE), cfg)
    with KeypointDB(db) as k, pytest.raises(DatabaseError) as refused:
        k.write_visits([pv], cfg, areas={"workshop": "their floor", "bedroom": "their floor"})
    assert 'bedroom (in "ground floor" here, "their floor" in the import)' in str(refused.value)
    with sqlite3.connect(db) as c:
        assert 2 == c.execute("SELECT count(*) FROM visits").fetchone()[0]
