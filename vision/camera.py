"""The camera's horizontal field of view, measured from a sweep turning on the spot.

Why: `default` places every keypoint by its bearing, which the field of view gives
(`votes.hfov_deg`, 48.8 deg unless set), and a lab's webcam rarely comes with its own. A
turn moves the shared features of two frames by f x the turn (f the focal length in
pixels), so turns measured assuming a field of view h come out scaled by
f_true / f(h). A sweep measured all the way round must add up to 360 deg, whatever the
odometry says; where a step cannot be measured (a bare wall) the measured steps are
compared with the odometry's instead (a robot that turns 3 % too far then reads 3 % too
far; where the step back on to the first frame is measured, the odometry enters only
through the steps that were not). Iterating h until the scale is 1 gives the camera's
field of view: on renders at 40-75 deg, within 0.1 deg where the circle closes, within
1.3 deg from a robot's odometry that turns 0.3 deg a step too far.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass

from vision.config import VisionConfig, changed_settings
from vision.database import KeypointDB
from vision.phase_turn import TurnImages
from vision.turns import CLOSING_MAX_ERROR_DEG, closing_step, step_turn
from vision.visits import SetRecord

STEP_MAX_ERROR_DEG = 6.0  # a step measured with a field of view 25 % off is 2.5 deg off
MIN_STEPS = 12  # fewer measured steps say too little
ITERATIONS = 8
TOLERANCE_DEG = 0.05


# measured this far from the assumed field of view, a sweep says the worker is told another
# camera's (a sweep that does not close measures within about 1.5 deg)
DIFFERS_DEG = 3.0


def camera_differs(measured_deg: float | None, assumed_deg: float | None) -> bool:
    return (
        measured_deg is not None
        and assumed_deg is not None
        and abs(measured_deg - assumed_deg) > DIFFERS_DEG
    )


# closed sweeps measure within 0.3 deg of the truth (renders at 40-75 deg, the
# overshooting robot): sweeps further apart than this were taken by different cameras
AGREE_DEG = 1.0


@dataclass(frozen=True)
class CameraChoice:
    """The field of view to read the stored sweeps at: the configured one, or the one the
    stored sweeps measured (`measured`, their median) where every sweep that closed its
    circle agrees on one (`agree`) and it differs from the configured by more than a
    sweep can be off."""

    hfov_deg: float
    measured: float | None
    closed: int
    agree: bool

    @property
    def adopted(self) -> bool:
        return self.measured is not None and self.hfov_deg == self.measured


def stored_choice(db: KeypointDB, configured_deg: float) -> CameraChoice:
    """choose_hfov over what the visits of `db` measured when they were written."""
    return choose_hfov([(h, closed) for _, _, h, closed in db.cameras()], configured_deg)


def worker_config(db: KeypointDB, config: VisionConfig) -> VisionConfig:
    """`config` at the field of view a worker served with it reads the sweeps of `db` at:
    its own where its spec sets votes.hfov_deg, else the stored visits' choice."""
    if "votes.hfov_deg" in changed_settings(config.name):
        return config
    hfov = stored_choice(db, config.votes.hfov_deg).hfov_deg
    return config.model_copy(update={"votes": config.votes.model_copy(update={"hfov_deg": hfov})})


def choose_hfov(measured: Sequence[tuple[float, bool]], configured_deg: float) -> CameraChoice:
    """What a worker reads its sweeps at, from the (field of view, closed) its stored
    visits measured (KeypointDB.cameras). Only closed sweeps count: a sweep that did not
    close leans on the odometry, which a robot's wheels make 1-3 % wrong."""
    closed = sorted(h for h, c in measured if c)
    if not closed:
        return CameraChoice(configured_deg, None, 0, True)
    median = round(statistics.median(closed), 1)
    agree = all(abs(h - median) <= AGREE_DEG for h in closed)
    use = median if agree and camera_differs(median, configured_deg) else configured_deg
    return CameraChoice(use, median, len(closed), agree)


@dataclass(frozen=True)
class FovEstimate:
    """A sweep's measured field of view: from `steps` measured steps; `closed` where the
    step back on to the first frame was measured too, so the circle's 360 deg, not the
    odometry, scales the measured steps (the odometry enters only through the steps
    that could not be measured)."""

    hfov_deg: float
    steps: int
    closed: bool


def _scale(records: Sequence[SetRecord], hfov_deg: float) -> tuple[float, int, bool] | None:
    """Measured turns over true turns, with `hfov_deg` assumed; the steps and closure."""
    odo = [r.heading_deg for r in records]
    made = TurnImages(hfov_deg)
    pairs = [(k, k + 1, odo[k + 1] - odo[k], STEP_MAX_ERROR_DEG) for k in range(len(odo) - 1)]
    closing = closing_step(odo[-1] - odo[0])
    if closing is not None:
        pairs.append((len(odo) - 1, 0, closing, CLOSING_MAX_ERROR_DEG))
    measured = odometry = 0.0
    steps = 0
    round_the_circle = False  # the closing step back on to the first frame was measured
    for n, (i, j, step, max_error) in enumerate(pairs):
        images = made.pair(i, records[i].image, j, records[j].image)
        turn = step_turn(records[i], records[j], hfov_deg, step, images, max_error)
        if turn is not None:
            measured, odometry, steps = measured + turn, odometry + step, steps + 1
            round_the_circle = closing is not None and n == len(pairs) - 1
    if steps < MIN_STEPS:
        return None
    if round_the_circle:
        assert closing is not None
        # round the circle: the measured steps make 360 less what the odometry says of the
        # few it could not measure (so its error enters only through those)
        rest = sum(step for _, _, step, _ in pairs[:-1]) - (odometry - closing)
        return measured / (360.0 - rest), steps, True
    return measured / odometry, steps, False


def estimate_hfov(records: Sequence[SetRecord], assumed_deg: float) -> FovEstimate | None:
    """The field of view of the camera that took one visit's sets (heading order, with
    their images where a bare wall needs them), starting from `assumed_deg`; None where
    too few steps can be measured."""
    h = assumed_deg
    found = None
    for _ in range(ITERATIONS):
        got = _scale(records, h)
        if got is None:
            return None
        scale, steps, closed = got
        # measured = true x f_true / f(h) and f = (w / 2) / tan(h / 2)
        new = math.degrees(2.0 * math.atan(math.tan(math.radians(h) / 2.0) / scale))
        found = FovEstimate(round(new, 2), steps, closed)
        if abs(new - h) < TOLERANCE_DEG:
            break
        h = new
    return found
