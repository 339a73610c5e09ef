"""Turns measured between neighbouring frames, and what they do for a drifting robot."""

import cv2
import numpy as np
import pytest

from hal.world.equirect import HFOV_DEG, render_view
from vision.config import preset
from vision.database import KeypointDB, SetRecord
from vision.extract import extract
from vision.heading import wrap180
from vision.session import Localiser
from vision.turns import measured_turn, visit_headings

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
