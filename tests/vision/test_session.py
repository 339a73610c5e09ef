"""Localisation sweeps end to end on real (synthetic) images."""

import cv2
import numpy as np
import pytest

from hal.world.equirect import render_view
from robotd.errors import DatabaseError
from vision.config import preset
from vision.database import KeypointDB
from vision.session import Localiser

from .conftest import sweep_frames, visit_of


def _make_db(tmp_path_factory, panos, config):
    path = tmp_path_factory.mktemp("db") / "k.sqlite"
    kdb = KeypointDB(path)
    for place, pano in panos.items():
        kdb.add_visit(place, "A", sweep_frames(pano), preset(config))
    return kdb


@pytest.fixture(scope="module")
def db(tmp_path_factory, panos):
    kdb = _make_db(tmp_path_factory, panos, "default")
    yield kdb
    kdb.close()


@pytest.fixture(scope="module")
def thesis_db(tmp_path_factory, panos):
    kdb = _make_db(tmp_path_factory, panos, "thesis")
    yield kdb
    kdb.close()


def _query(pano, start_deg, n, seed=5):
    seen = visit_of(pano, 0.0, seed)
    return [(render_view(seen, start_deg + 10 * i, 320, 240), 10.0 * i) for i in range(n)]


@pytest.mark.parametrize("config", ["thesis", "default"])
def test_sweep_finds_the_right_place(db, thesis_db, panos, config):
    """Six frames from room2, started at 23 deg: room2 ranks first."""
    sweep = Localiser(thesis_db if config == "thesis" else db, preset(config)).start()
    for img, h in _query(panos["room2"], 23.0, 6):
        d = sweep.add_frame(img, h)
    assert "room2" == d.ranking[0]


def test_decision_reports_every_place(db, panos):
    """Each decision carries a cumulative score per stored place."""
    sweep = Localiser(db).start()
    img, h = _query(panos["room0"], 0.0, 1)[0]
    assert {"room0", "room1", "room2"} == set(sweep.add_frame(img, h).scores)


def test_heading_estimate_recovers_the_start_offset(db, panos):
    """A sweep started at 23 deg: the latest frame's heading is estimated within 10 deg."""
    sweep = Localiser(db).start()
    for img, h in _query(panos["room2"], 23.0, 8):
        d = sweep.add_frame(img, h)
    assert abs(((d.heading_deg - (23.0 + 70.0)) + 180) % 360 - 180) <= 10.0


def test_finish_without_confidence_is_unknown(db):
    """Frames of a blank wall: the final answer is unknown, not a guess."""
    sweep = Localiser(db).start()
    blank = np.full((240, 320, 3), 128, np.uint8)
    sweep.add_frame(blank, 0.0)
    assert "unknown" == sweep.finish().status


def test_other_extraction_settings_are_refused(thesis_db):
    """A database extracted for `thesis` is refused by `default`, naming the setting that
    differs, the preset that extracts as the file was, and re-extraction."""
    with pytest.raises(DatabaseError) as err:
        Localiser(thesis_db, preset("default"))
    said = str(err.value)
    assert "extract.upright is False there, True in default" in said
    assert "preset thesis extracts as the file was: use --config thesis" in said
    assert "offload db reextract" in said


def test_empty_database_is_refused(tmp_path):
    """Localising against a database without places is a clear error."""
    with KeypointDB(tmp_path / "e.sqlite") as kdb, pytest.raises(DatabaseError, match="no places"):
        Localiser(kdb).start()


def test_gray_and_bgr_frames_score_alike(db, panos):
    """A gray frame gives the same decision as its BGR original."""
    img, h = _query(panos["room0"], 0.0, 1)[0]
    a = Localiser(db).start().add_frame(img, h)
    b = Localiser(db).start().add_frame(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), h)
    assert a.scores == b.scores
