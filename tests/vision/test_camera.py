"""The camera's field of view measured from a sweep turning on the spot."""

from functools import partial
from pathlib import Path

import cv2
import numpy as np
import pytest

from hal.world.equirect import render_view
from vision.camera import estimate_hfov
from vision.config import preset
from vision.extract import extract
from vision.visits import SetRecord

PANO = Path(__file__).resolve().parents[2] / "hal" / "world" / "demo" / "panos" / "kitchen_A.jpg"


def _held(image):
    return image


def _sweep(hfov_deg: float, overshoot_deg: float = 0.0, noise_deg: float = 0.0):
    """36 frames of the demo kitchen at `hfov_deg`, the odometry saying 10 deg a step
    while the robot turns 10 + overshoot (+ noise)."""
    pano = cv2.imread(str(PANO))
    rng = np.random.default_rng(3)
    true, records = 13.0, []
    for k in range(36):
        img = render_view(pano, true, 320, 240, hfov_deg)
        f = extract(img, preset("default").extract)
        keep = np.ones(len(f.keypoints), bool)
        rec = SetRecord("kitchen", "A", 10.0 * k, f.keypoints, f.descriptors, keep, 320, 240)
        records.append(SetRecord(**{**rec.__dict__, "image": partial(_held, img)}))
        true += 10.0 + overshoot_deg + rng.normal(0.0, noise_deg)
    return records


@pytest.mark.parametrize("hfov", [40.0, 60.0, 75.0])
def test_a_sweep_round_the_circle_gives_its_cameras_field_of_view(hfov):
    """Assuming 48.8 deg, a camera of 40, 60 or 75 is measured within 0.2 deg."""
    got = estimate_hfov(_sweep(hfov), 48.8)
    assert got is not None and got.steps >= 30
    assert abs(got.hfov_deg - hfov) < 0.2


def test_a_robot_that_turns_too_far_is_measured_by_the_closed_circle():
    """The robot turns 0.3 deg a step too far (+-1 deg): the closing step back on to the
    first frame takes the sweep's drift, and the circle still adds up to 360."""
    got = estimate_hfov(_sweep(60.0, 0.3, 1.0), 48.8)
    assert got is not None and got.closed
    assert abs(got.hfov_deg - 60.0) < 0.3


def test_too_few_measured_steps_say_nothing():
    records = _sweep(60.0)[:8]  # not round, and too few steps
    assert estimate_hfov(records, 48.8) is None


def test_the_worker_reads_at_what_the_closed_sweeps_agree_on():
    """Hand cases of choose_hfov: only closed sweeps count, they must agree within 1 deg
    of their median, and it must differ from the configured by more than 3 deg."""
    from vision.camera import choose_hfov

    # two closed sweeps at 60.0 and 60.4: their median, rounded to 0.1
    c = choose_hfov([(60.0, True), (60.4, True), (52.0, False)], 48.8)
    assert (60.2, True, True, 2) == (c.hfov_deg, c.adopted, c.agree, c.closed)
    # within 3 deg of the configured: the configured
    c = choose_hfov([(50.5, True)], 48.8)
    assert (48.8, False, 50.5) == (c.hfov_deg, c.adopted, c.measured)
    # two cameras: the configured, and they disagree
    c = choose_hfov([(60.0, True), (48.8, True)], 48.8)
    assert (48.8, False, False) == (c.hfov_deg, c.adopted, c.agree)
    # no closed sweep: nothing measured to adopt
    c = choose_hfov([(60.0, False)], 48.8)
    assert (48.8, None, True) == (c.hfov_deg, c.measured, c.agree)


def test_offload_db_camera_measures_every_stored_visit(tmp_path, capsys):
    """A database taught by a 60 deg camera: `offload db camera` measures it from the
    stored sweeps and says how to serve it; a learn says the same (VisitInfo)."""
    import json

    from offload.cli import main as offload
    from offload.codec import encode_image
    from vision.database import KeypointDB

    pano = cv2.imread(str(PANO))
    frames = [
        (float(h), encode_image(render_view(pano, h, 320, 240, 60.0), "jpeg"))
        for h in range(0, 360, 10)
    ]
    with KeypointDB(tmp_path / "k.sqlite") as db:
        info = db.add_visit("kitchen", "A", frames)
    assert info.camera_differs and abs(info.camera_hfov_deg - 60.0) < 0.5
    path = str(tmp_path / "k.sqlite")
    assert 0 == offload(["db", "camera", "--db", path, "--json"])
    got = json.loads(capsys.readouterr().out)
    assert 48.8 == got["assumed_deg"] and abs(got["median_deg"] - 60.0) < 0.5
    assert got["closed_agree"] and abs(got["worker_reads_at_deg"] - 60.0) < 0.5
    assert 0 == offload(["db", "camera", "--db", path])
    assert "a worker served with --config default reads the sweeps at 60." in (
        capsys.readouterr().out
    )
    with KeypointDB(tmp_path / "k.sqlite") as db:  # stored with the visit
        ((place, visit, hfov, closed),) = db.cameras()
    assert ("kitchen", "A", True) == (place, visit, closed) and abs(hfov - 60.0) < 0.5


def test_offload_db_camera_says_what_a_worker_reads_an_old_database_at(tmp_path, capsys):
    """A visit written before the database stored each sweep's estimate (schema < 4, its
    column empty): `offload db camera` still measures it, but says a worker reads the
    sweeps at the configured 48.8 deg (it counts only stored estimates) and how to store
    one; after `offload db reextract` both say 60, the text one beside the other."""
    import json
    import sqlite3

    from offload.cli import main as offload
    from offload.codec import encode_image
    from vision.database import KeypointDB

    pano = cv2.imread(str(PANO))
    frames = [
        (float(h), encode_image(render_view(pano, h, 320, 240, 60.0), "jpeg"))
        for h in range(0, 360, 10)
    ]
    path = tmp_path / "k.sqlite"
    with KeypointDB(path) as db:
        db.add_visit("kitchen", "A", frames)
    with sqlite3.connect(path) as conn:  # as a visit stored before schema 4 holds it
        conn.execute("UPDATE visits SET camera_hfov_deg = NULL, camera_closed = NULL")
    assert 0 == offload(["db", "camera", "--db", str(path), "--json"])
    got = json.loads(capsys.readouterr().out)
    assert abs(got["median_deg"] - 60.0) < 0.5 and 48.8 == got["worker_reads_at_deg"]
    assert 1 == got["visits_without_stored_estimate"]
    assert [None] == [v["stored_hfov_deg"] for v in got["visits"]]
    assert 0 == offload(["db", "camera", "--db", str(path)])
    out = capsys.readouterr().out
    assert "(none stored with the visit)" in out and "`offload db reextract` stores" in out
    assert 0 == offload(["db", "reextract", "--db", str(path)])
    capsys.readouterr()
    assert 0 == offload(["db", "camera", "--db", str(path), "--json"])
    got = json.loads(capsys.readouterr().out)
    assert abs(got["worker_reads_at_deg"] - 60.0) < 0.5
    assert 0 == got["visits_without_stored_estimate"]
    assert 0 == offload(["db", "camera", "--db", str(path)])  # both, side by side
    line = capsys.readouterr().out.splitlines()[0]
    assert line.startswith("kitchen/A: 60.") and "; stored with the visit 60." in line
