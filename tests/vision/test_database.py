"""The keypoint database file and the dataset import, including refused imports."""

import shutil
import sqlite3

import numpy as np
import pytest

from offload.cli import main as offload
from robotd.errors import DatabaseError, DatasetError
from vision.config import preset
from vision.database import KeypointDB
from vision.schema import SCHEMA_VERSION

from .conftest import sweep_frames


def _snapshot(path):
    with sqlite3.connect(path) as c:
        return [
            c.execute(f"SELECT count(*) FROM {t}").fetchone()[0]
            for t in ("places", "visits", "sets", "frames")
        ]


def test_add_visit_stores_every_heading(tmp_path, panos):
    """One visit: 36 sets with keypoints and their frames."""
    with KeypointDB(tmp_path / "k.sqlite") as db:
        info = db.add_visit("room0", "A", sweep_frames(panos["room0"]))
        assert (36, 36) == (info.sets, db.stats().sets)
        assert info.keypoints > 0


def test_database_is_wal_and_versioned(tmp_path):
    """The file uses WAL and carries the schema version."""
    KeypointDB(tmp_path / "k.sqlite").close()
    with sqlite3.connect(tmp_path / "k.sqlite") as c:
        assert ("wal", SCHEMA_VERSION) == (
            c.execute("PRAGMA journal_mode").fetchone()[0],
            c.execute("PRAGMA user_version").fetchone()[0],
        )


def test_newer_schema_is_refused(tmp_path):
    """A file from a newer program is refused, not altered."""
    with sqlite3.connect(tmp_path / "k.sqlite") as c:
        c.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    with pytest.raises(DatabaseError, match="newer"):
        KeypointDB(tmp_path / "k.sqlite")


def test_stored_frame_round_trips(tmp_path, panos):
    """The source JPEG is kept byte for byte, for re-extraction."""
    frames = sweep_frames(panos["room0"])
    with KeypointDB(tmp_path / "k.sqlite") as db:
        db.add_visit("room0", "A", frames)
        assert frames[3][1] == db.frame("room0", "A", 30.0)
        # a loaded set decodes its frame when asked (a turn over a bare wall needs it)
        record = db.sets()[3]
        assert record.heading_deg == 30.0
        assert record.image().shape == (240, 320, 3)


def test_bad_frame_writes_nothing(tmp_path, panos):
    """A frame that does not decode fails the whole visit; the file is unchanged."""
    frames = sweep_frames(panos["room0"])
    frames[5] = (50.0, b"not a jpeg")
    with KeypointDB(tmp_path / "k.sqlite") as db:
        db.add_visit("room1", "A", sweep_frames(panos["room1"]))
        before = _snapshot(db.path)
        with pytest.raises(DatasetError, match="heading 50"):
            db.add_visit("room0", "A", frames)
        assert before == _snapshot(db.path)


def test_duplicate_visit_is_refused(tmp_path, panos):
    """Adding a stored visit again needs replace."""
    frames = sweep_frames(panos["room0"])
    with KeypointDB(tmp_path / "k.sqlite") as db:
        db.add_visit("room0", "A", frames)
        with pytest.raises(DatabaseError, match="already"):
            db.add_visit("room0", "A", frames)


def test_other_extraction_settings_are_refused(tmp_path, panos):
    """Features of two extraction settings never mix in one file."""
    frames = sweep_frames(panos["room0"])
    root = preset("thesis").model_copy(
        update={"extract": preset("thesis").extract.model_copy(update={"root_sift": True})}
    )
    with KeypointDB(tmp_path / "k.sqlite") as db:
        db.add_visit("room0", "A", frames)
        with pytest.raises(DatabaseError, match="re-extract"):
            db.add_visit("room0", "B", frames, root)


def test_import_then_stats(tmp_path, dataset, capsys):
    """`offload db import` stores every visit; `stats --json` counts them."""
    db = tmp_path / "k.sqlite"
    assert 0 == offload(["db", "import", str(dataset), "--db", str(db)])
    capsys.readouterr()
    assert 0 == offload(["db", "stats", "--db", str(db), "--json"])
    out = capsys.readouterr().out
    assert '"visits": 6' in out


def _broken_copy(tmp_path, dataset, breaker):
    copy = tmp_path / "ds"
    shutil.copytree(dataset, copy)
    return copy, breaker(copy)


@pytest.mark.parametrize(
    "breaker, message",
    [
        (
            lambda d: (d / "room1" / "B" / "120.jpg").write_bytes(b"\xff\xd8garbage") or "120.jpg",
            "120.jpg",
        ),
        (
            lambda d: (
                (d / "room2" / "A" / "070.jpg").rename(d / "room2" / "A" / "seventy.jpg")
                or "seventy.jpg"
            ),
            "seventy.jpg",
        ),
        (lambda d: (d / "room0" / "B" / "340.jpg").unlink() or "B", "missing heading"),
        (lambda d: (d / "room0" / "A").rename(d / "room0" / "A b") or "A b", "A b"),
    ],
)
def test_bad_dataset_is_refused_and_db_unchanged(tmp_path, dataset, capsys, breaker, message):
    """Corrupt image, bad name, missing heading: error naming the file, DB as it was."""
    db = tmp_path / "k.sqlite"
    with KeypointDB(db) as kdb:
        kdb.add_visit("old", "A", sweep_frames(_any_pano()))
    before = _snapshot(db)
    copy, _ = _broken_copy(tmp_path, dataset, breaker)
    assert 2 == offload(["db", "import", str(copy), "--db", str(db)])
    assert message in capsys.readouterr().err
    assert before == _snapshot(db)


def _any_pano():
    from .conftest import make_pano

    return make_pano(7)


def test_prune_reports_fewer_keypoints(tmp_path, dataset, capsys):
    """`offload db prune` keeps a subset of the keypoints."""
    db = tmp_path / "k.sqlite"
    offload(["db", "import", str(dataset), "--db", str(db)])
    with KeypointDB(db) as kdb:
        s = kdb.prune()
    assert 0 < s.keypoints_pruned < s.keypoints


def test_a_version_1_file_is_migrated_and_its_visits_measured_on_load(tmp_path, panos):
    """A file written before measured headings were stored (schema 1) gains their table;
    its visits carry none and are measured when loaded."""
    from vision.session import load_model

    path = tmp_path / "k.sqlite"
    with KeypointDB(path) as db:
        db.add_visit("room0", "A", sweep_frames(panos["room0"]))
        measured = load_model(db, preset("default")).set_heading
    with sqlite3.connect(path) as c:
        c.execute("DROP TABLE measured_headings")
        c.execute("ALTER TABLE places DROP COLUMN area")  # schema 3's
        c.execute("ALTER TABLE visits DROP COLUMN camera_hfov_deg")  # schema 4's
        c.execute("ALTER TABLE visits DROP COLUMN camera_closed")
        c.execute("PRAGMA user_version = 1")
    with KeypointDB(path) as db:
        with sqlite3.connect(path) as c:
            assert SCHEMA_VERSION == c.execute("PRAGMA user_version").fetchone()[0]
        assert all(r.measured_heading_deg is None for r in db.sets(48.8))
        assert (1, 0) == (db.stats().visits, db.stats().visits_measured)
        assert np.allclose(load_model(db, preset("default")).set_heading, measured, atol=1e-6)
