"""The `thesis` configuration end to end against numbers worked out by hand.

Descriptors are one-hot rows (index i -> 200 at column i): two rows match (distance 0)
exactly when their indices are equal, any other pair is sqrt(2) apart, so m_s is a count.
Database: P/A at 0 (indices 0-9), 10 (10-17), 20 (20-24), 180 (30-39); P/B at 5 (0-4,
40-44), 95 (50-59); Q/A at 0 (60-69), 10 (0-2, 70-76).
"""

import numpy as np
import pytest

from vision.config import DecideConfig, preset
from vision.decide import decide
from vision.extract import Features
from vision.prune import keep_masks
from vision.session import Sweep, build_model
from vision.visits import SetRecord


def _desc(idx: list[int]) -> np.ndarray:
    d = np.zeros((len(idx), 128), np.uint8)
    d[np.arange(len(idx)), idx] = 200
    return d


def _kp(n: int) -> np.ndarray:
    kp = np.zeros((n, 6), np.float32)
    kp[:, :2] = (160.0, 120.0)
    return kp


def _rec(place: str, visit: str, h: float, idx: list[int]) -> SetRecord:
    return SetRecord(place, visit, h, _kp(len(idx)), _desc(idx), np.ones(len(idx), bool), 320, 240)


def _frame(idx: list[int]) -> Features:
    return Features(_kp(len(idx)), _desc(idx), 320, 240)


R = range
RECORDS = [
    _rec("P", "A", 0.0, [*R(0, 10)]),
    _rec("P", "A", 10.0, [*R(10, 18)]),
    _rec("P", "A", 20.0, [*R(20, 25)]),
    _rec("P", "A", 180.0, [*R(30, 40)]),
    _rec("P", "B", 5.0, [*R(0, 5), *R(40, 45)]),
    _rec("P", "B", 95.0, [*R(50, 60)]),
    _rec("Q", "A", 0.0, [*R(60, 70)]),
    _rec("Q", "A", 10.0, [0, 1, 2, *R(70, 77)]),
]
# index 0 twice: P/A@0's keypoint 0 must count once (the thesis's multiple matching)
FRAME_1 = [0, 0, *R(1, 6), *R(10, 15), *R(20, 24), *R(30, 37), *R(50, 54), *R(60, 64)]
FRAME_2 = [*R(60, 77)]
FRAME_3 = [*R(0, 10)]


def _sweep(frames: list[list[int]]) -> Sweep:
    cfg = preset("thesis")
    sweep = Sweep(build_model(RECORDS, cfg), cfg)
    for i, f in enumerate(frames):
        sweep.add_features(_frame(f), 10.0 * i)
    return sweep


def test_frame_place_scores_by_hand():
    """Frame 1, per visit spread x sum, visits summed per place.

    P/A: m/k = 6/10, 5/8, 4/5, 7/10 (0.6 0.625 0.8 0.7); top three at 20, 180, 10 ->
    gaps 10, 160, 190 -> d 190 -> spread 0.5 + 0.5 (190-120)/(340-120) = 145/220;
    sum 2.725 -> 2.725 * 145/220 = 1.7960227...
    P/B (own headings 5, 95): 5/10, 4/10; n 2 -> d 270 -> 0.5 + 0.5 (270-180)/(350-180)
    = 130/170; sum 0.9 -> 0.9 * 130/170 = 0.6882352...  P = 2.4842580...
    Q/A: 4/10 at 0; 3 matches at 10 is not > 3 -> 0; n 1 -> spread 1 -> Q = 0.4."""
    expected = {"P": 2.725 * 145 / 220 + 0.9 * 130 / 170, "Q": 0.4}
    assert expected == pytest.approx(_sweep([FRAME_1]).decisions[-1].scores, abs=1e-12)


def test_cumulative_scores_sum_frames_by_hand():
    """Frames 2 and 3 add to frame 1's scores.

    Frame 2: Q/A 10/10 at 0 and 7/10 at 10, n 2, d 350 -> spread 1 -> +1.7; P +0.
    Frame 3: P/A 10/10 at 0 (n 1: 1.0), P/B 5/10 at 5 (0.5) -> P +1.5; Q/A at 10 has 3
    matches -> +0. P = 2.4842580... + 1.5 = 3.9842580..., Q = 0.4 + 1.7 = 2.1."""
    expected = {"P": 2.725 * 145 / 220 + 0.9 * 130 / 170 + 1.5, "Q": 2.1}
    actual = _sweep([FRAME_1, FRAME_2, FRAME_3]).decisions[-1].scores
    assert expected == pytest.approx(actual, abs=1e-12)


def test_ratio_above_threshold_is_not_yet_by_hand():
    """After frames 1-2: 2.1 / 2.4842580... = 0.8453228... >= 0.6 -> not_yet."""
    d = _sweep([FRAME_1, FRAME_2]).decisions[-1]
    assert ("not_yet", pytest.approx(2.1 / (2.725 * 145 / 220 + 0.9 * 130 / 170))) == (
        d.status,
        d.ratio,
    )


def test_ratio_below_threshold_is_confident_by_hand():
    """After frames 1-3: 2.1 / 3.9842580... = 0.5270743... < 0.6 -> confident, P."""
    d = _sweep([FRAME_1, FRAME_2, FRAME_3]).decisions[-1]
    expected = ("confident", "P", pytest.approx(2.1 / (2.725 * 145 / 220 + 0.9 * 130 / 170 + 1.5)))
    assert expected == (d.status, d.best_place, d.ratio)


def test_ratio_of_exactly_the_threshold_is_not_safe():
    """Thesis rule: safe only *under* 0.6; 3 / 5 = 0.6 is not."""
    rule = preset("thesis").decide
    assert DecideConfig() == rule
    assert "not_yet" == decide({"a": 5.0, "b": 3.0}, 1, rule).status


def test_pruning_keeps_what_an_adjoining_heading_sees_by_hand():
    """Headings 355, 5, 15 (a 5 deg start offset; 355 and 5 adjoin across north).

    355: 0, 1 -> 0 seen at 5 -> kept; 1 nowhere -> cut.
    5: 0, 2, 3 -> 0 at 355, 2 at 15 -> kept; 3 only here -> cut.
    15: 2, 4 -> 2 at 5 -> kept; 4 nowhere (355 is 20 deg away) -> cut."""
    sets = [_desc([0, 1]), _desc([0, 2, 3]), _desc([2, 4])]
    masks = keep_masks(sets, [355.0, 5.0, 15.0])
    assert [[True, False], [True, True, False], [True, False]] == [m.tolist() for m in masks]
