"""The turns of a sweep measured from its frames, not taken from the odometry.

Why: a robot turning on the spot does not turn by what its odometry says. The simulated
robot turns 0.3 deg too far per 10 deg step, with 1 deg of noise (hal.world.imperfect, as
the thesis's Pioneer did); over a sweep that adds up to about 10 deg, and the scorer places
every stored keypoint's bearing with those headings. Consecutive frames 10 deg apart share
most of their 48.8 deg view, and a turn about the vertical moves every shared feature by
the turn in azimuth at the same elevation: the median shift of their matches measures the
turn to a few hundredths of a degree. Chaining the measured turns gives headings in the
frame of the sweep's first frame.

Where a step has too few keypoints (a bare wall), the two frames are compared whole
(vision.phase_turn). A step neither measures keeps the odometry's.
"""

from __future__ import annotations

import hashlib
import math
from collections import OrderedDict
from collections.abc import Sequence
from functools import lru_cache
from typing import Any, Protocol, cast

import numpy as np

from vision.extract import Features
from vision.heading import wrap180
from vision.match import unit_descriptors
from vision.phase_turn import (
    ImageSource,
    TurnImagePair,
    TurnImages,
    phase_turn,
    reduced,
)
from vision.visits import SetRecord
from vision.votes import bearings

RATIO = 0.8  # Lowe's ratio test between the two frames' keypoints
MIN_AGREEING = 8  # matches within AGREE_DEG of the median shift
AGREE_DEG = 0.5
MAX_ELEVATION_CHANGE_DEG = 1.0
CLOSING_MAX_ERROR_DEG = 25.0  # a sweep's drift: 0.3 deg a step for the simulated robot
# how far one turn of a robot may be off its odometry's, per degree turned (the simulated
# robot's turns are off by 1 deg a 10 deg step, hal.kinematics)
ODOMETRY_SD_PER_DEG = 0.1
MEASURED_WEIGHT = 100.0  # a measured turn, to 0.1 deg (1 / 0.1 ** 2)
# The version of how a visit's headings are measured: a database stores them with it when
# a visit is written (vision.database), and headings of another version are measured again
METHOD = 1


# threadpoolctl is untyped: its controller and the limit context it returns are Any
def _one_blas_thread() -> Any:
    """A context with OpenBLAS on one thread. Why: a product this small gains nothing from
    two threads, and OpenBLAS's threads spin on after it, taking the CPU from faiss's
    OpenMP threads in the HNSW search that follows: with two, the default model's
    per-frame time on ZInD was 9.2 ms, with one 3.5 ms (search 6.5 -> 2.0 ms)."""
    return _controller().limit(limits=1, user_api="blas")


@lru_cache(maxsize=1)
def _controller() -> Any:
    """The process's thread pools, looked up once (a lookup walks the loaded libraries)."""
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


def closing_step(turned_deg: float) -> float | None:
    """The step from a frame `turned_deg` round from a sweep's first back on to it, when
    the sweep has come most of the way round (the two frames can share a view)."""
    closing = 360.0 - turned_deg
    return closing if 0.0 < closing < 90.0 else None


class Frame(Protocol):
    """What a turn is measured from: a query's Features or a stored SetRecord."""

    # Read-only properties: both are frozen dataclasses, which plain attributes here
    # (settable protocol members) would not match.
    @property
    def keypoints(self) -> np.ndarray: ...
    @property
    def descriptors(self) -> np.ndarray: ...
    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...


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


def step_turn(
    a: Frame,
    b: Frame,
    hfov_deg: float,
    odometry_deg: float,
    images: TurnImagePair | None = None,
    max_error_deg: float = 3.0,
) -> float | None:
    """The turn from frame a to frame b: from their keypoints (`measured_turn`), else from
    their whole images (`phase_turn`) where `images` gives their turn images and the
    odometry says they overlap by half."""
    turn = measured_turn(a, b, hfov_deg, odometry_deg, max_error_deg)
    # whole frames are compared only where they share at least half their view (a sweep
    # coming round tries its closing step from 90 deg away)
    if turn is not None or images is None or abs(odometry_deg) > hfov_deg / 2.0:
        return turn
    ia, ib = images[0](), images[1]()
    if ia is None or ib is None:
        return None
    return phase_turn(ia, ib, hfov_deg, odometry_deg, max_error_deg)


def visit_headings(records: Sequence[SetRecord], hfov_deg: float) -> np.ndarray:
    """The headings of one visit's sets (in heading order) in the frame of the first:
    every step measured between neighbouring sets where it can be (keypoints, else the
    sets' images where they have them). A full turn closes on itself, so where the step
    from the last set back to the first is measured too, the steps that could not be
    (bare walls) share what the measured ones leave of 360 deg instead of each keeping the
    odometry's error."""
    odo = np.asarray([r.heading_deg for r in records], np.float64)
    n = len(records)
    if n < 2:
        return odo.copy()
    made = TurnImages(hfov_deg)

    def images(i: int, j: int) -> TurnImagePair:
        return made.pair(i, records[i].image, j, records[j].image)

    steps = np.diff(odo)
    measured = np.zeros(n - 1, bool)
    for k in range(n - 1):
        turn = step_turn(records[k], records[k + 1], hfov_deg, float(steps[k]), images(k, k + 1))
        if turn is not None:
            steps[k], measured[k] = turn, True
    closing = closing_step(odo[-1] - odo[0])
    if closing is not None and not measured.all():
        # the whole sweep's drift is in this step: allow for it
        back = step_turn(
            records[-1], records[0], hfov_deg, closing, images(n - 1, 0), CLOSING_MAX_ERROR_DEG
        )
        if back is not None:
            free = ~measured
            steps[free] += (360.0 - back - steps.sum()) / free.sum()
    return cast(np.ndarray, np.r_[odo[0], odo[0] + np.cumsum(steps)])


class SweepTurns:
    """A sweep's headings frame by frame, as it turns: each frame's turn from the one before
    measured where it can be (keypoints, else the frames' images where given), and once the
    sweep has come most of the way round, the turn on to its first frame closes the circle.

    A sweep that looks round coarse first (robotd.order) comes back a lap later beside a
    frame it took, which shares most of its view where the frame before (30-40 deg away,
    more than half the view) shares little: its turn from that frame is measured too.
    Such turns make loops, and the headings are then the least-squares fit of every turn
    measured so far (each to 0.1 deg) and the odometry's steps (each to 0.5 deg and 10 % of
    the step), so a step of the first lap that could not be measured is put right by the
    laps after it."""

    def __init__(self, hfov_deg: float) -> None:
        self.hfov_deg = hfov_deg
        self._made = TurnImages(hfov_deg)
        # by frame number: features, odometry, image source, and how far the odometry says
        # the robot had turned (either way) since the first frame
        self._frames: list[tuple[Features, float, ImageSource, float]] = []
        self._headings: list[float] = []
        # turns (a, b, deg from frame a to frame b, weight) and whether any make a loop
        self._turns: list[tuple[int, int, float, float]] = []
        self._loops = False

    def heading(self, feats: Features, odometry_deg: float, image: ImageSource = None) -> float:
        """This frame's heading in the frame of the sweep's first."""
        i = len(self._frames)
        turned = 0.0
        if not self._frames:
            heading = odometry_deg
        else:
            p_feats, p_odometry, p_image, p_turned = self._frames[-1]
            step = wrap180(odometry_deg - p_odometry)
            turned = p_turned + abs(step)
            turn = step_turn(
                p_feats,
                feats,
                self.hfov_deg,
                step,
                self._made.pair(i - 1, p_image, i, image),
                _allowed(abs(step)),
            )
            if turn is None:
                self._turns.append(
                    (i - 1, i, step, 1.0 / (0.5 + ODOMETRY_SD_PER_DEG * abs(step)) ** 2)
                )
            else:
                self._turns.append((i - 1, i, turn, MEASURED_WEIGHT))
            heading = self._headings[-1] + (step if turn is None else turn)
            if abs(step) > self.hfov_deg / 2.0:
                # the frame before shares less than half the view: look beside
                self._beside(i, feats, odometry_deg, image, turned, heading)
            heading = self._closing(i, feats, odometry_deg, image, heading)
            if self._loops:
                heading = self._fit(heading)
            # the first frame's and this one's turn images are the likeliest needed again
            self._made.keep_only({0, i})
        # any frame may be beside a later one: keep a small grey copy of its image (what its
        # turn image is made from), not the frame itself
        self._frames.append((feats, odometry_deg, reduced(image), turned))
        self._headings.append(heading)
        return heading

    def _beside(
        self,
        i: int,
        feats: Features,
        odometry_deg: float,
        image: ImageSource,
        turned: float,
        heading: float,
    ) -> None:
        """The turn from the earlier frame nearest this one by the headings as they stand
        (`heading` this one's guess; the latest of equals), where that is not the frame
        before, nor the first where the closing step measures it. By the headings, not
        the odometry: after a lap a robot's odometry may be tens of degrees off where it
        points."""
        closes = self._closing_guess(odometry_deg, heading) is not None
        gaps = [abs(wrap180(heading - h)) for h in self._headings]
        candidates = range(1 if closes else 0, i)
        if not candidates:
            return
        r = min(candidates, key=lambda k: (gaps[k], -k))
        if r == i - 1:
            return
        r_feats, _, r_image, r_turned = self._frames[r]
        turn = step_turn(
            r_feats,
            feats,
            self.hfov_deg,
            wrap180(heading - self._headings[r]),
            self._made.pair(r, r_image, i, image),
            _allowed(turned - r_turned),
        )
        if turn is not None:
            self._turns.append((r, i, turn, MEASURED_WEIGHT))
            self._loops = True

    def _closing(
        self, i: int, feats: Features, odometry_deg: float, image: ImageSource, heading: float
    ) -> float:
        """Once the sweep has come most of the way round, the turn on to its first frame:
        the heading it gives, or `heading` where it cannot be measured."""
        f_feats, f_odometry, f_image, _ = self._frames[0]
        closing = self._closing_guess(odometry_deg, heading)
        if closing is None:
            return heading
        back = step_turn(
            feats,
            f_feats,
            self.hfov_deg,
            closing,
            self._made.pair(i, image, 0, f_image),
            CLOSING_MAX_ERROR_DEG,
        )
        if back is None:
            return heading
        self._turns.append((i, 0, back, MEASURED_WEIGHT))
        return f_odometry + 360.0 - back

    def _closing_guess(self, odometry_deg: float, heading: float) -> float | None:
        """The step on to the first frame where the sweep has come most of the way round:
        by the odometry, or once turns make loops (a coarse sweep's laps, over which the
        odometry drifts by tens of degrees) by the headings as they stand."""
        if self._loops:
            return closing_step((heading - self._headings[0]) % 360.0)
        return closing_step(odometry_deg - self._frames[0][1])

    def _fit(self, heading: float) -> float:
        """Every frame's heading refitted to all the turns (the first frame's held), and
        this frame's (`heading` its guess)."""
        x = np.asarray([*self._headings, heading], np.float64)
        n, m = x.size, len(self._turns)
        a = np.zeros((m, n))
        b = np.zeros(m)
        for k, (u, v, turn, w) in enumerate(self._turns):
            # the turn as the difference of the headings as they stand, +- 360
            now = x[v] - x[u]
            sw = math.sqrt(w)
            a[k, v], a[k, u] = sw, -sw
            b[k] = sw * (now + wrap180(turn - now))
        fitted = np.linalg.lstsq(a[:, 1:], b - a[:, 0] * x[0], rcond=None)[0]
        self._headings[1:] = [float(h) for h in fitted[:-1]]
        return float(fitted[-1])


def _allowed(turned_deg: float) -> float:
    """How far a measured turn may be from the odometry's guess after the robot turned
    `turned_deg` (either way) between the two frames: 3 deg for every 10 deg turned (three
    times the simulated robot's 1 deg a 10 deg step, which grows with the turn), at most a
    sweep's drift."""
    return min(CLOSING_MAX_ERROR_DEG, 3.0 * max(1.0, turned_deg / 10.0))


class VisitHeadingCache:
    """Measured headings per visit, kept while the same sets come back: the benchmark
    builds a model per fold from one corpus, and a worker reloads its whole database after
    every visit it learns. A visit is known by its sets' headings and a digest of their
    descriptors (what it was measured from), not by the objects that carry them; measuring
    costs ~0.3 ms a step from keypoints and ~3 ms over a bare wall (two frames decoded
    and phase-correlated), the digest ~0.2 ms a set."""

    def __init__(self, size: int = 4096) -> None:
        self._size = size
        self._items: OrderedDict[tuple[object, ...], np.ndarray] = OrderedDict()

    def get(self, records: Sequence[SetRecord], hfov_deg: float) -> np.ndarray:
        # sets without their frames measure fewer steps: another entry
        key = (
            hfov_deg,
            *((r.heading_deg, r.image is not None, _digest(r.descriptors)) for r in records),
        )
        hit = self._items.get(key)
        if hit is not None:
            self._items.move_to_end(key)
            return hit
        headings = visit_headings(records, hfov_deg)
        self._items[key] = headings
        if len(self._items) > self._size:
            self._items.popitem(last=False)
        return headings


def _digest(a: np.ndarray) -> bytes:
    return hashlib.blake2b(np.ascontiguousarray(a).data, digest_size=16).digest()


CACHE = VisitHeadingCache()
