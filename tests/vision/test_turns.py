"""Turns measured between neighbouring frames, and what they do for a drifting robot."""

import itertools

import cv2
import numpy as np
import pytest

from hal.world.equirect import HFOV_DEG, render_view
from vision.config import preset
from vision.database import KeypointDB
from vision.extract import extract
from vision.heading import wrap180
from vision.phase_turn import phase_turn, turn_image
from vision.session import Localiser
from vision.turns import SweepTurns, measured_turn, visit_headings
from vision.visits import SetRecord

from .conftest import visit_of

CFG = preset("default")


def _feats(pano, heading):
    return extract(render_view(pano, heading, 320, 240), CFG.extract)


def _turn(a, b, odometry):
    return measured_turn(a, b, HFOV_DEG, odometry)


@pytest.mark.parametrize("true_turn", [10.0, 10.7, 8.6, -10.4])
def test_a_turn_between_two_frames_is_measured(panos, true_turn):
    a = _feats(panos["room0"], 41.0)
    b = _feats(panos["room0"], 41.0 + true_turn)
    got = _turn(a, b, 10.0 if true_turn > 0 else -10.0)
    assert got is not None
    assert abs(got - true_turn) < 0.1


def test_frames_that_share_nothing_keep_the_odometry(panos):
    a = _feats(panos["room0"], 0.0)
    assert _turn(a, _feats(panos["room0"], 120.0), 10.0) is None  # no overlap
    assert _turn(a, _feats(panos["room1"], 10.0), 10.0) is None  # another room


def _drifting(n=36, bias=0.3, sd=1.0, seed=5):
    """True headings of a sweep commanded in 10 deg turns that overshoot, as
    hal.world.imperfect's robot does."""
    rng = np.random.default_rng(seed)
    return np.cumsum(np.r_[0.0, 10.0 + bias + rng.normal(0, sd, n - 1)])


def test_a_stored_visit_is_placed_with_its_measured_turns(panos):
    true = _drifting()
    records = []
    for k, h in enumerate(true):
        f = _feats(panos["room2"], float(h))
        records.append(
            SetRecord(
                "room2", "A", 10.0 * k, f.keypoints, f.descriptors, np.ones(len(f), bool), 320, 240
            )
        )
    got = visit_headings(records, HFOV_DEG)
    odometry_error = np.abs(10.0 * np.arange(36) - true).max()
    assert odometry_error > 3.0
    # steps that could not be measured share what closing the circle leaves
    assert np.abs(got - true).max() < 1.0
    assert abs(got[-1] - true[-1]) < 0.1


def _frames(pano, true_headings):
    """JPEG frames rendered at the true headings, labelled with the odometry's 10 deg steps."""
    out = []
    for k, h in enumerate(true_headings):
        ok, buf = cv2.imencode(".jpg", render_view(pano, float(h), 320, 240))
        assert ok
        out.append((10.0 * k, buf.tobytes()))
    return out


def test_a_drifting_robot_is_told_where_it_points(tmp_path, panos):
    """Taught and put down again with turns that overshoot by 0.3 deg and +-1 deg a step:
    with turns measured from the frames, the heading on the last frame is within 1 deg of
    where the robot truly points in the taught sweep's frame; from the odometry it is off
    by the drift."""
    db = KeypointDB(tmp_path / "k.sqlite")
    db.add_visit("room1", "A", _frames(panos["room1"], _drifting(seed=1)), CFG)
    db.add_visit("room0", "A", _frames(panos["room0"], 10.0 * np.arange(36)), CFG)
    seen = visit_of(panos["room1"], 0.0, seed=3)
    put_down = 57.0 + _drifting(seed=2)
    errors = {}
    for visual in (True, False):
        cfg = CFG.model_copy(
            update={"votes": CFG.votes.model_copy(update={"visual_turns": visual})}
        )
        sweep = Localiser(db, cfg).start()
        for k, h in enumerate(put_down):
            sweep.add_frame(render_view(seen, float(h), 320, 240), 10.0 * k)
        d = sweep.finish()
        assert d.best_place == "room1"
        errors[visual] = abs(wrap180(d.heading_deg - put_down[-1]))
    db.close()
    assert errors[True] < 1.0
    assert errors[False] > 3.0


def test_a_robot_looking_round_coarse_first_is_told_where_it_points(panos):
    """A sweep in three laps of 30 deg steps (robotd.order) turns three times as far as
    one a step at a time, and a robot whose turns overshoot by 3 % drifts three times as
    far. From the second lap each frame's turn is measured from the frame 10 deg beside it
    taken a lap before (the frame before is 40 deg away), and the loops those turns make
    put right the first lap's steps that could not be measured (30 deg apart, the frames
    share little): every heading from then on is within 0.5 deg of the truth, where the
    odometry's drifts by over 10."""
    from robotd.order import sweep_order

    rng = np.random.default_rng(4)
    order = sweep_order(36, 10.0, 30.0)
    commanded = [10.0 * n for n in order]
    true = [57.0]
    for a, b in itertools.pairwise(commanded):
        true.append(true[-1] + 1.03 * wrap180(b - a) + rng.normal(0.0, 0.3))
    live = SweepTurns(HFOV_DEG)
    got = [
        live.heading(_feats(panos["room1"], t), c, render_view(panos["room1"], t, 320, 240))
        for c, t in zip(commanded, true, strict=True)
    ]
    truth = np.asarray(true) - true[0]
    error = np.abs([wrap180(g - t) for g, t in zip(got, truth, strict=True)])
    assert error[12:].max() < 0.5
    assert error[:12].max() < 3.0  # the first lap's own
    assert np.abs([wrap180(c - t) for c, t in zip(commanded, truth, strict=True)]).max() > 10.0


def _bare_room(width=1024, height=512, seed=0):
    """A white room as SIFT sees nothing in it: four walls shaded a little differently
    (soft corners), a brighter ceiling, a door frame, the plaster's faint grain."""
    rng = np.random.default_rng(seed)
    x = np.arange(width)
    shade = np.full(width, 225.0)
    for i, c in enumerate(np.sort(rng.choice(width, 4, replace=False))[1:]):
        shade = np.where(x >= c, 212.0 + 6 * i, shade)
    shade = cv2.GaussianBlur(shade[None, :].astype(np.float32), (0, 0), 3)[0]
    img = np.repeat(np.repeat(shade[None, :, None], height, 0), 3, 2)
    img[: height // 3] *= 1.06
    door = int(rng.integers(0, width - 60))
    cv2.rectangle(img, (door, height // 3), (door + 50, 4 * height // 5), (170, 170, 170), 3)
    img += rng.normal(0, 1.5, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("true_turn", [10.4, 9.3, -10.2])
def test_a_turn_over_a_bare_wall_is_measured_from_the_whole_frames(true_turn):
    room = _bare_room()
    a, b = render_view(room, 200.0, 320, 240), render_view(room, 200.0 + true_turn, 320, 240)
    odometry = 10.0 if true_turn > 0 else -10.0
    assert _turn(extract(a, CFG.extract), extract(b, CFG.extract), odometry) is None
    got = phase_turn(turn_image(a, HFOV_DEG), turn_image(b, HFOV_DEG), HFOV_DEG, odometry)
    assert got is not None
    assert abs(got - true_turn) < 0.1
    # a frame twice the size is halved first, and measures the same
    big = [cv2.resize(v, (640, 480), interpolation=cv2.INTER_CUBIC) for v in (a, b)]
    got_big = phase_turn(*(turn_image(v, HFOV_DEG) for v in big), HFOV_DEG, odometry)
    assert got_big is not None and abs(got_big - true_turn) < 0.1


def test_a_blank_frame_keeps_the_odometry():
    grey = np.full((240, 320, 3), 128, np.uint8)
    rng = np.random.default_rng(0)
    noisy = np.clip(grey + rng.normal(0, 2, grey.shape), 0, 255).astype(np.uint8)
    a, b = turn_image(grey, HFOV_DEG), turn_image(noisy, HFOV_DEG)
    assert phase_turn(a, b, HFOV_DEG, 10.0) is None
    # and a shift far from the odometry's is not believed
    room = _bare_room()
    c, d = (turn_image(render_view(room, h, 320, 240), HFOV_DEG) for h in (0.0, 10.0))
    assert phase_turn(c, d, HFOV_DEG, 20.0) is None


def test_a_bare_visit_is_placed_with_its_frames():
    """A drifting robot sweeping a bare room: with its frames, every step is measured (the
    stored sweep from the images its database holds, the live sweep from the frames it
    takes); from keypoints alone the odometry's drift stays."""
    room = _bare_room(seed=2)
    true = _drifting(seed=4)
    views = [render_view(room, float(h), 320, 240) for h in true]
    feats = [extract(v, CFG.extract) for v in views]

    def records(with_images):
        return [
            SetRecord(
                "bare",
                "A",
                10.0 * k,
                f.keypoints,
                f.descriptors,
                np.ones(len(f), bool),
                320,
                240,
                (lambda v=v: v) if with_images else None,
            )
            for k, (f, v) in enumerate(zip(feats, views, strict=True))
        ]

    assert np.abs(visit_headings(records(True), HFOV_DEG) - true).max() < 0.5
    assert np.abs(visit_headings(records(False), HFOV_DEG) - true).max() > 3.0
    live = SweepTurns(HFOV_DEG)
    got = [live.heading(f, 10.0 * k, v) for k, (f, v) in enumerate(zip(feats, views, strict=True))]
    assert np.abs(np.asarray(got) - true).max() < 0.5


def test_a_reloaded_database_does_not_measure_its_visits_again(tmp_path, panos):
    """The worker reloads its database after every visit it learns: the same stored sets
    (new objects) keep their measured headings; a visit learned again is measured anew."""
    from vision.turns import VisitHeadingCache

    cache = VisitHeadingCache()
    db = KeypointDB(tmp_path / "k.sqlite")
    db.add_visit("room1", "A", _frames(panos["room1"], _drifting(seed=1)), CFG)
    first = cache.get(db.sets(), HFOV_DEG)
    assert cache.get(db.sets(), HFOV_DEG) is first
    db.add_visit("room1", "A", _frames(panos["room1"], _drifting(seed=6)), CFG, replace=True)
    again = cache.get(db.sets(), HFOV_DEG)
    assert again is not first
    assert np.abs(again - _drifting(seed=6)).max() < 1.0
    db.close()


def _stored_headings(db, hfov=HFOV_DEG):
    return [r.measured_heading_deg for r in db.sets(hfov)]


def test_a_written_visit_keeps_the_headings_measured_from_its_frames(tmp_path, panos):
    """A visit's headings are measured once, when it is written, and loading reads them (a
    worker starting on a database of hundreds of visits does not measure them all again):
    for the field of view and the method they were measured with; a visit written again or
    re-extracted is measured anew."""
    true = _drifting(seed=2)
    with KeypointDB(tmp_path / "k.sqlite") as db:
        db.add_visit("room2", "A", _frames(panos["room2"], true), CFG)
        stored = np.asarray(_stored_headings(db), np.float64)
        assert 1 == db.stats().visits_measured
        assert np.abs(stored - visit_headings(db.sets(), HFOV_DEG)).max() < 1e-6
        assert np.abs(stored - true).max() < 1.0
        assert [None] * 36 == _stored_headings(db, HFOV_DEG + 10.0)
        assert [None] * 36 == [r.measured_heading_deg for r in db.sets()]
        # loading takes what is stored: headings altered in the file come back altered
        with db._conn as c:
            c.execute("UPDATE measured_headings SET headings=?", ((stored + 1.0).tobytes(),))
        assert np.allclose(Localiser(db, CFG).model.set_heading, stored + 1.0)
        # headings measured by another version of vision.turns are measured again
        with db._conn as c:
            c.execute("UPDATE measured_headings SET method=method + 1")
        assert np.abs(Localiser(db, CFG).model.set_heading - stored).max() < 1e-6
        other = _drifting(seed=8)
        db.add_visit("room2", "A", _frames(panos["room2"], other), CFG, replace=True)
        assert np.abs(np.asarray(_stored_headings(db)) - other).max() < 1.0
        assert 1 == db._conn.execute("SELECT count(*) FROM measured_headings").fetchone()[0]
        with db._conn as c:
            c.execute("UPDATE visits SET camera_hfov_deg=NULL")
        db.reextract(CFG)
        again = np.asarray(_stored_headings(db), np.float64)
        assert np.abs(again - other).max() < 1.0
        # and its camera's field of view measured anew
        assert [("room2", "A")] == [(p, v) for p, v, _, _ in db.cameras()]


def test_a_thesis_database_stores_no_measured_headings(tmp_path, panos):
    """The thesis model takes the odometry's headings: nothing is measured or stored."""
    with KeypointDB(tmp_path / "k.sqlite") as db:
        db.add_visit("room2", "A", _frames(panos["room2"], _drifting()), preset("thesis"))
        assert 0 == db._conn.execute("SELECT count(*) FROM measured_headings").fetchone()[0]
