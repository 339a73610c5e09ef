"""The turns of a sweep measured from its frames, not taken from the odometry.

Why: a robot turning on the spot does not turn by what its odometry says. The simulated
robot turns 0.3 deg too far per 10 deg step, with 1 deg of noise (hal.world.imperfect, as
the thesis's Pioneer did); over a sweep that adds up to about 10 deg, and the scorer places
every stored keypoint's bearing with those headings. Consecutive frames 10 deg apart share
most of their 48.8 deg view, and a turn about the vertical moves every shared feature by
the turn in azimuth at the same elevation: the median shift of their matches measures the
turn to a few hundredths of a degree. Chaining the measured turns gives headings in the
frame of the sweep's first frame; a step without enough agreeing matches (a bare wall)
keeps the odometry's.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from functools import lru_cache
from typing import Protocol

import numpy as np

from vision.database import SetRecord
from vision.extract import Features
from vision.match import unit_descriptors
from vision.votes import bearings

RATIO = 0.8  # Lowe's ratio test between the two frames' keypoints
MIN_AGREEING = 8  # matches within AGREE_DEG of the median shift
AGREE_DEG = 0.5
MAX_ELEVATION_CHANGE_DEG = 1.0
CLOSING_MAX_ERROR_DEG = 25.0  # a sweep's drift: 0.3 deg a step for the simulated robot


def _one_blas_thread():  # type: ignore[no-untyped-def]
    """A context with OpenBLAS on one thread. Why: a product this small gains nothing from
    two threads, and OpenBLAS's threads spin on after it, taking the CPU from faiss's
    OpenMP threads in the HNSW search that follows: with two, the default model's
    per-frame time on ZInD was 9.2 ms, with one 3.5 ms (search 6.5 -> 2.0 ms)."""
    return _controller().limit(limits=1, user_api="blas")


@lru_cache(maxsize=1)
def _controller():  # type: ignore[no-untyped-def]
    """The process's thread pools, looked up once (a lookup walks the loaded libraries)."""
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


def _closing_step(turned_deg: float) -> float | None:
    """The step from a frame `turned_deg` round from a sweep's first back on to it, when
    the sweep has come most of the way round (the two frames can share a view)."""
    closing = 360.0 - turned_deg
    return closing if 0.0 < closing < 90.0 else None


class Frame(Protocol):
    """What a turn is measured from: a query's Features or a stored SetRecord."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    width: int
    height: int


def measured_turn(
    a: Frame, b: Frame, hfov_deg: float, odometry_deg: float, max_error_deg: float = 3.0
) -> float | None:
    """How far (deg, CCW) the camera turned from frame a to frame b, from the keypoints
    both see; None when fewer than MIN_AGREEING matches agree or the measurement is more
    than `max_error_deg` from the odometry's `odometry_deg` (no overlap, a repeated
    texture)."""
    a_xy, a_desc, b_xy, b_desc = a.keypoints, a.descriptors, b.keypoints, b.descriptors
    if len(a_desc) < 2 or len(b_desc) < 2:
        return None
    with _one_blas_thread():
        dots = unit_descriptors(a_desc) @ unit_descriptors(b_desc).T
    # mutual nearest neighbours whose nearest is clearly nearer than the second
    ib = np.argmax(dots, axis=1)
    top2 = np.partition(dots, dots.shape[1] - 2, axis=1)[:, -2:]
    dist = np.sqrt(np.maximum(0.0, 2.0 - 2.0 * top2))
    mutual = np.argmax(dots, axis=0)[ib] == np.arange(len(a_desc))
    ia = np.nonzero(mutual & (dist[:, 1] < RATIO * dist[:, 0]))[0]
    ib = ib[ia]
    if ia.size < MIN_AGREEING:
        return None
    wh = np.tile(np.asarray((a.width, a.height), np.float64), (ia.size, 1))
    zero = np.zeros(ia.size)
    az_a, el_a = bearings(a_xy[ia, :2].astype(np.float64), zero, wh, hfov_deg)
    az_b, el_b = bearings(b_xy[ib, :2].astype(np.float64), zero, wh, hfov_deg)
    # a feature at world azimuth alpha shows at alpha - heading: the turn is az_a - az_b
    shift = (az_a - az_b)[np.abs(el_a - el_b) < MAX_ELEVATION_CHANGE_DEG]
    if shift.size < MIN_AGREEING:
        return None
    agree = shift[np.abs(shift - np.median(shift)) < AGREE_DEG]
    if agree.size < MIN_AGREEING:
        return None
    turn = float(agree.mean())
    return turn if abs(turn - odometry_deg) <= max_error_deg else None


def visit_headings(records: Sequence[SetRecord], hfov_deg: float) -> np.ndarray:
    """The headings of one visit's sets (in heading order) in the frame of the first:
    every step measured between neighbouring sets where it can be. A full turn closes on
    itself, so where the step from the last set back to the first is measured too, the
    steps that could not be (bare walls) share what the measured ones leave of 360 deg
    instead of each keeping the odometry's error."""
    odo = np.asarray([r.heading_deg for r in records], np.float64)
    n = len(records)
    if n < 2:
        return odo.copy()
    steps = np.diff(odo)
    measured = np.zeros(n - 1, bool)
    for k in range(n - 1):
        a, b = records[k], records[k + 1]
        turn = measured_turn(a, b, hfov_deg, float(steps[k]))
        if turn is not None:
            steps[k], measured[k] = turn, True
    closing = _closing_step(odo[-1] - odo[0])
    if closing is not None and not measured.all():
        # the whole sweep's drift is in this step: allow for it
        back = measured_turn(records[-1], records[0], hfov_deg, closing, CLOSING_MAX_ERROR_DEG)
        if back is not None:
            free = ~measured
            steps[free] += (360.0 - back - steps.sum()) / free.sum()
    return np.r_[odo[0], odo[0] + np.cumsum(steps)]


class SweepTurns:
    """A sweep's headings frame by frame, as it turns: each frame's turn from the one
    before measured where it can be, and once the sweep has come most of the way round,
    the turn on to its first frame closes the circle."""

    def __init__(self, hfov_deg: float) -> None:
        self.hfov_deg = hfov_deg
        self._first: tuple[Features, float] | None = None  # features, odometry
        self._prev: tuple[Features, float, float] | None = None  # + heading

    def heading(self, feats: Features, odometry_deg: float) -> float:
        """This frame's heading in the frame of the sweep's first."""
        if self._prev is None:
            heading = odometry_deg
            self._first = (feats, odometry_deg)
        else:
            p_feats, p_odometry, p_heading = self._prev
            step = odometry_deg - p_odometry
            turn = measured_turn(p_feats, feats, self.hfov_deg, step)
            heading = p_heading + (step if turn is None else turn)
            f_feats, f_odometry = self._first
            closing = _closing_step(odometry_deg - f_odometry)
            if closing is not None:
                back = measured_turn(feats, f_feats, self.hfov_deg, closing, CLOSING_MAX_ERROR_DEG)
                if back is not None:
                    heading = f_odometry + 360.0 - back
        self._prev = (feats, odometry_deg, heading)
        return heading


class VisitHeadingCache:
    """Measured headings per visit, kept while the same record objects come back (the
    benchmark builds a model per fold from one corpus): measuring costs ~0.3 ms a step."""

    def __init__(self, size: int = 4096) -> None:
        self._size = size
        self._items: OrderedDict[tuple[float, ...], tuple[Sequence[SetRecord], np.ndarray]] = (
            OrderedDict()
        )

    def get(self, records: Sequence[SetRecord], hfov_deg: float) -> np.ndarray:
        key = (*map(id, records), hfov_deg)
        hit = self._items.get(key)
        if hit is not None:
            self._items.move_to_end(key)
            return hit[1]
        headings = visit_headings(records, hfov_deg)
        # the records are held with their headings, so their ids stay theirs
        self._items[key] = (list(records), headings)
        if len(self._items) > self._size:
            self._items.popitem(last=False)
        return headings


CACHE = VisitHeadingCache()
