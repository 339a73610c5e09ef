"""How well exposed a frame, and a sweep, is for localising: too dark, too clipped or too
bare a sweep is said where it is imported (`offload db import`, `offload db stats`),
learnt (the learn's final, robotctl's result) or a camera is checked (`python -m hal
check`), where nothing would say it otherwise: a black sweep imports and learns without an
error, and a learn of it is told nothing, which reads as good news.

Per frame: its mean grey, the share of its pixels clipped (>= 250) and crushed (<= 5),
from one 256-bin histogram, and its SIFT keypoints where they are known. A sweep is judged
by its median frame, so a few frames facing a window or a bare wall do not make it bad.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

if TYPE_CHECKING:
    from vision.db_read import ReadDB

CLIPPED_GREY = 250  # a pixel at or above it is white: no texture left to describe
CRUSHED_GREY = 5  # at or below it, black

# The thresholds, from a lab's walk of the demo world at 320x240 (SIFT, default preset),
# each visit's median frame: well exposed, mean grey 138-160, 0.0 % clipped, 35-112
# keypoints (its hallway the barest); at -2 stops mean grey 36-39, 1-11 keypoints; at -3
# stops mean grey 18-20, 0 keypoints (2 of 6 places told); at a gain of 0.03 mean grey 4,
# 0 keypoints; at +1.5 stops 66-84 % clipped (three times the frames to a safe decision),
# at +2.5 stops 89-99 % (1 of 6 places safe), x6 93 %.
# -3 stops (mean grey 18-20) is recognised once `default` stretches dark frames before
# SIFT (extract.normalise = dark: 18 of 18 places, 17 confident; docs/bench.md "Light
# changes"), so only a mean under 10, four stops under or darker, is too dark: stretched,
# such a frame is mostly its sensor noise (a gain of 0.03: 630 "keypoints" a frame). A
# sweep at -3 stops extracted without the stretch (`thesis`) is still said, as too bare.
DARK_MEAN_GREY = 10.0
# More than 30 % of the pixels white is over +1 stop (well exposed: 0.0 %, with the sim's
# exposure jitter 7 %): a third of the view has nothing left to match.
CLIPPED_SHARE = 0.30
# Under 20 keypoints a frame, a set's score needs 4 matched (the model's min orientation
# matches) of a few: the barest well exposed visit has 35, one at -2 stops 1-11.
BARE_KEYPOINTS = 20.0

_TAIL = "a place taught from it is recognised poorly or not at all"
_ADVICE = {
    "dark": "check the camera's exposure (its gain, the room's lights, a lens cap)",
    "clipped": "check the camera's exposure (turn its gain or exposure time down)",
    "bare": "check the camera's exposure and focus, or teach the place from a spot that "
    "sees more than bare walls",
}


@dataclass(frozen=True)
class FrameExposure:
    """One frame's exposure: mean grey 0-255, shares 0-1, SIFT keypoints if known."""

    mean_grey: float
    clipped: float
    crushed: float
    keypoints: int | None = None

    def problem(self) -> str | None:
        """ "dark", "clipped", "bare" (too few keypoints), or None for a frame fit to use."""
        return _problem(self.mean_grey, self.clipped, self.keypoints)

    def advice(self) -> str:
        """What to check for the frame's problem (empty for a frame fit to use)."""
        problem = self.problem()
        return "" if problem is None else f"{_ADVICE[problem]}; {_TAIL}"


def frame_exposure(image: np.ndarray, keypoints: int | None = None) -> FrameExposure:
    """The exposure of a uint8 grey, BGR or BGRA `image` (cost: one 256-bin histogram)."""
    from vision.extract import to_gray

    gray = to_gray(image)
    hist = cv2.calcHist([gray], [0], None, [256], [0, 256]).ravel()
    total = float(hist.sum()) or 1.0
    return FrameExposure(
        mean_grey=float(hist @ np.arange(256)) / total,
        clipped=float(hist[CLIPPED_GREY:].sum()) / total,
        crushed=float(hist[: CRUSHED_GREY + 1].sum()) / total,
        keypoints=keypoints,
    )


def encoded_exposure(data: bytes, keypoints: int | None = None) -> FrameExposure | None:
    """The exposure of a JPEG/PNG frame's bytes; None where they do not decode (advice
    only: the frame's own check is where it is refused)."""
    arr = np.frombuffer(data, np.uint8)
    image = cv2.imdecode(arr, cv2.IMREAD_GRAYSCALE) if arr.size else None
    return None if image is None else frame_exposure(image, keypoints)


@dataclass(frozen=True)
class SweepExposure:
    """A sweep's exposure, by its median frame; `problem` says why it is unfit (None: fit),
    `bad` how many of its `frames` have that problem."""

    frames: int
    mean_grey: float
    clipped: float
    crushed: float
    keypoints: float | None  # a frame, median (None: not known)
    problem: str | None
    bad: int

    def said(self, name: str) -> str | None:
        """The warning for the sweep `name` (place/visit), None for one fit to use."""
        if self.problem is None:
            return None
        kp = "" if self.keypoints is None else f", {self.keypoints:.0f} keypoints a frame"
        seen = f"mean grey {self.mean_grey:.0f}{kp}"
        if self.problem == "clipped":
            seen = f"{100 * self.clipped:.0f} % of pixels clipped, {seen}"
        return (
            f"{name}: {self.bad} of {self.frames} frames too {self.problem} ({seen}):"
            f" {_ADVICE[self.problem]}; {_TAIL}"
        )

    @classmethod
    def from_dict(cls, got: object) -> SweepExposure | None:
        """The verdict a worker's final carried (`as_dict`), its unknown keys left out (a
        newer worker's); None where there is none or it is not one."""
        if not isinstance(got, dict) or got.get("problem") not in (None, *_ADVICE):
            return None
        numbers = ("frames", "mean_grey", "clipped", "crushed", "bad")
        if not all(isinstance(got.get(k), int | float) for k in numbers):
            return None
        if not isinstance(got.get("keypoints"), int | float | None):
            return None
        return cls(**{k: got[k] for k in cls.__dataclass_fields__ if k in got})

    def as_dict(self) -> dict[str, Any]:
        """The fields as the learn's final carries them (`visit.exposure`), the shares
        rounded; the mean grey and keypoints not, so the robot says what the worker logs."""
        d = asdict(self)
        d["clipped"], d["crushed"] = round(self.clipped, 4), round(self.crushed, 4)
        return d


def sweep_exposure(
    frames: Sequence[FrameExposure], keypoints_a_frame: float | None = None
) -> SweepExposure:
    """The verdict on a sweep's `frames` (at least one); `keypoints_a_frame` stands for
    the frames' own counts where only the sweep's is known (a database's stats)."""
    if not frames:
        raise ValueError("a sweep's exposure needs at least one frame")
    counts = [f.keypoints for f in frames if f.keypoints is not None]
    kp = keypoints_a_frame if keypoints_a_frame is not None else _median(counts)
    grey = float(np.median([f.mean_grey for f in frames]))
    clipped = float(np.median([f.clipped for f in frames]))
    problem = _problem(grey, clipped, kp)
    bad = (
        0
        if problem is None
        else sum(_problem(f.mean_grey, f.clipped, f.keypoints) == problem for f in frames)
    )
    if problem == "bare" and not counts:  # one count for the whole sweep: all of it
        bad = len(frames)
    return SweepExposure(
        frames=len(frames),
        mean_grey=grey,
        clipped=clipped,
        crushed=float(np.median([f.crushed for f in frames])),
        keypoints=kp,
        problem=problem,
        bad=bad,
    )


def visit_exposure(frames: Sequence[bytes], keypoints: Sequence[int]) -> SweepExposure | None:
    """The verdict on a sweep from its encoded frames and each one's keypoints; None where
    none decodes."""
    got = [encoded_exposure(d, k) for d, k in zip(frames, keypoints, strict=True)]
    ok = [g for g in got if g is not None]
    return sweep_exposure(ok) if ok else None


def _median(values: Sequence[int]) -> float | None:
    return float(np.median(values)) if values else None


def _problem(mean_grey: float, clipped: float, keypoints: float | None) -> str | None:
    if mean_grey < DARK_MEAN_GREY:
        return "dark"
    if clipped > CLIPPED_SHARE:
        return "clipped"
    if keypoints is not None and keypoints < BARE_KEYPOINTS:
        return "bare"
    return None


def stored_exposures(db: ReadDB) -> dict[tuple[str, str], SweepExposure]:
    """(place, visit) -> the verdict on each visit `db` holds, from its stored frames and
    its keypoints a frame (the sets' mean: what the database counts without reading a
    descriptor). A visit whose frames are no longer stored is left out."""
    counts = db.visit_keypoints(pruned=False)
    out = {}
    for place, visit, headings in db.visit_headings():
        got = [encoded_exposure(d) for d in db.visit_frames(place, visit)]
        frames = [g for g in got if g is not None]
        if frames:
            kp = counts.get((place, visit), 0) / max(len(headings), 1)
            out[(place, visit)] = sweep_exposure(frames, kp)
    return out
