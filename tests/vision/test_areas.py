"""Areas: places of one open-plan space, declared in the database, answered by decisions."""

import json
import re
import shutil
import sqlite3

import pytest

from hal.world.equirect import render_view
from offload.cli import main as offload
from robotd.errors import DatabaseError
from vision.bench import run_benchmark
from vision.config import preset
from vision.database import KeypointDB
from vision.schema import SCHEMA_VERSION
from vision.session import Localiser

from .conftest import sweep_frames, visit_of


@pytest.fixture(scope="module")
def db_file(tmp_path_factory, panos):
    """Visit A of each test room, extracted once for the module (108 frames) and copied for
    each test: the tests change its areas."""
    path = tmp_path_factory.mktemp("areas") / "k.sqlite"
    with KeypointDB(path) as kdb:
        for place, pano in panos.items():
            kdb.add_visit(place, "A", sweep_frames(pano))
    return path


@pytest.fixture
def db(tmp_path, db_file):
    for part in db_file.parent.glob("k.sqlite*"):  # with any -wal beside it
        shutil.copy(part, tmp_path / part.name)
    kdb = KeypointDB(tmp_path / "k.sqlite")
    yield kdb
    kdb.close()


def test_places_are_put_in_an_area_and_taken_out(db):
    assert {} == db.areas()
    assert {"room0": "open", "room1": "open"} == db.set_area("open", ["room0", "room1"])
    assert {"room0": "open", "room1": "open"} == db.stats().areas
    assert {"room1": "open"} == db.set_area(None, ["room0"])


def test_an_unknown_place_is_refused_and_nothing_is_written(db):
    said = r"no place 'kitchen' in .*: teach it first \(it holds room0, room1, room2\)$"
    with pytest.raises(DatabaseError, match=said):
        db.set_area("open", ["room0", "kitchen"])
    assert {} == db.areas()
    with pytest.raises(DatabaseError, match="an area needs a name"):
        db.set_area(" ", ["room0"])


def test_an_area_name_that_would_break_a_line_is_refused(db):
    """An area's name is shown in robotctl's line a frame: a line break, tab, control
    character, space at either end or over 128 characters is refused naming it, nothing
    written; words with spaces are a name ('ground floor')."""
    for area in ["a\nb", "tab\there", " lead", "trail ", "x" * 129, "bell\x07"]:
        rule = re.escape(f"bad area name {area!r}: 1-128 printable")
        with pytest.raises(DatabaseError, match=rule):
            db.set_area(area, ["room0"])
    assert {} == db.areas()
    assert {"room0": "ground floor"} == db.set_area("ground floor", ["room0"])


def test_a_schema_2_file_gains_areas(tmp_path, panos):
    path = tmp_path / "k.sqlite"
    with KeypointDB(path) as kdb:
        kdb.add_visit("room0", "A", sweep_frames(panos["room0"]))
    with sqlite3.connect(path) as c:
        c.execute("ALTER TABLE places DROP COLUMN area")
        c.execute("ALTER TABLE visits DROP COLUMN camera_hfov_deg")  # schema 4's
        c.execute("ALTER TABLE visits DROP COLUMN camera_closed")
        c.execute("PRAGMA user_version = 2")
    with KeypointDB(path) as kdb:
        assert {"room0": "open"} == kdb.set_area("open", ["room0"])
    with sqlite3.connect(path) as c:
        assert SCHEMA_VERSION == c.execute("PRAGMA user_version").fetchone()[0]


def test_the_command_line_groups_and_lists(db, capsys):
    path = str(db.path)
    assert 0 == offload(["db", "area", "room0", "room2", "--area", "ground floor", "--db", path])
    assert "ground floor: room0, room2" in capsys.readouterr().out
    assert 2 == offload(["db", "area", "hall", "--area", "x", "--db", path])
    assert "no place 'hall'" in capsys.readouterr().err
    assert 0 == offload(["db", "area", "room0", "room2", "--none", "--db", path])
    assert "no areas" in capsys.readouterr().out


def test_taking_out_a_place_in_no_area_says_so(db, capsys):
    """`db area P --none` for a place in no area succeeds (exit 0) and says P was in none,
    where it said nothing of P; one taken out of its area is not said to be in none."""
    path = str(db.path)
    assert 0 == offload(["db", "area", "room0", "--area", "hall", "--db", path])
    capsys.readouterr()
    assert 0 == offload(["db", "area", "room1", "room0", "--none", "--db", path])
    assert "room1 was in no area\nno areas\n" == capsys.readouterr().out


def test_a_decision_names_the_area_of_its_place(db, panos):
    """A sweep in room1 of the area {room0, room1}: its decisions carry the area, and a
    sure place is a sure area."""
    db.set_area("open", ["room0", "room1"])
    sweep = Localiser(db, preset("default")).start()
    seen = visit_of(panos["room1"], 0.0, seed=7)
    for i in range(8):
        d = sweep.add_frame(render_view(seen, 10.0 * i, 320, 240), 10.0 * i)
    d = sweep.finish()
    assert ("room1", "open") == (d.best_place, d.area)
    assert d.area_ratio is not None and d.area_ratio <= d.ratio
    assert d.area_safe or not d.safe


def test_an_import_takes_the_datasets_areas_and_refuses_strays(tmp_path, dataset, capsys):
    copy = tmp_path / "ds"
    shutil.copytree(dataset, copy)
    (copy / "dataset.json").write_text(json.dumps({"areas": {"room0": "open", "room1": "open"}}))
    path = tmp_path / "k.sqlite"
    assert 0 == offload(["db", "import", str(copy), "--db", str(path)])
    with KeypointDB(path) as kdb:
        assert {"room0": "open", "room1": "open"} == kdb.areas()
    (copy / "dataset.json").write_text(json.dumps({"areas": {"room9": "open"}}))
    other = tmp_path / "other.sqlite"
    assert 2 == offload(["db", "import", str(copy), "--db", str(other)])
    assert "areas name places it lacks: ['room9']" in capsys.readouterr().err
    assert not other.exists()


def test_the_benchmark_judges_areas_where_the_dataset_has_them(tmp_path, dataset):
    """With room0 and room1 in one area every answer is also judged by area: a right
    place is a right area; without areas the summary has none."""
    copy = tmp_path / "ds"
    shutil.copytree(dataset, copy)
    (copy / "dataset.json").write_text(json.dumps({"areas": {"room0": "open", "room1": "open"}}))
    # nothing timed: the answers are the same, and each timed frame is extracted again
    run = run_benchmark(copy, ("default",), ("loo",), (True,), timed_frames=0)
    run = run["configs"][0]["runs"][0]
    s = run["summary"]
    assert s["top1"] <= s["area_top1"] == s["queries"]
    assert s["confident_right"] <= s["area_confident_right"] and 0 == s["area_confident_wrong"]
    assert all(q["area_correct"] for q in run["queries"])
    plain = run_benchmark(dataset, ("default",), ("loo",), (True,), timed_frames=0)
    plain = plain["configs"][0]["runs"][0]
    assert (None, None) == (plain["summary"]["area_top1"], plain["queries"][0]["area_correct"])
