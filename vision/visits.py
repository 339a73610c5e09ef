"""A sweep as the keypoint database takes and gives it: a visit prepared for storing
(decoded, extracted, pruned, its headings and the camera's field of view measured from its
frames, with no database access, so an import can do it before it opens the file), and
the sets the localiser loads."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import TYPE_CHECKING

import numpy as np

from robotd.errors import DatasetError
from vision.config import VisionConfig
from vision.extract import Features, decode, extract
from vision.prune import keep_masks

if TYPE_CHECKING:  # vision.camera measures SetRecords
    from vision.camera import FovEstimate


@dataclass(frozen=True)
class SetRecord:
    """One stored set, as the localiser loads it."""

    place: str
    visit: str
    heading_deg: float
    keypoints: np.ndarray
    descriptors: np.ndarray
    keep: np.ndarray
    width: int = 640
    height: int = 480
    # loads the set's frame (BGR) when a turn cannot be measured from its keypoints
    image: Callable[[], np.ndarray | None] | None = field(default=None, compare=False, repr=False)
    # the heading measured from the visit's frames (vision.turns), where the database holds
    # it for the field of view the sets were read for
    measured_heading_deg: float | None = None


@dataclass(frozen=True)
class MeasuredHeadings:
    """A visit's set headings (heading order) measured with vision.turns `method`."""

    hfov_deg: float
    method: int
    headings: np.ndarray


@dataclass(frozen=True)
class PreparedVisit:
    """A visit extracted and pruned, ready to be written."""

    place: str
    visit: str
    headings: list[float]
    frames: list[bytes]
    features: list[Features]
    keep: list[np.ndarray]
    measured: MeasuredHeadings | None = None
    camera: FovEstimate | None = None


def prepare_visit(
    place: str,
    visit: str,
    frames: Sequence[tuple[float, bytes]],
    config: VisionConfig,
    names: Sequence[str] | None = None,
) -> PreparedVisit:
    """Decode, extract and prune one sweep (no database access). DatasetError names the
    frame that does not decode; `names` are the frames' file names for the message."""
    if not frames:
        raise DatasetError(f"visit {place}/{visit}: no frames")
    if len({float(h) for h, _ in frames}) != len(frames):
        raise DatasetError(f"visit {place}/{visit}: a heading appears twice")
    # decoded once: extraction, and the bare-wall turns of measure_headings
    images = [
        decode(data, names[i] if names else f"{place}/{visit} heading {h:g}")
        for i, (h, data) in enumerate(frames)
    ]
    feats = [extract(img, config.extract) for img in images]
    return prepare_extracted(place, visit, frames, feats, [held(img) for img in images], config)


def prepare_extracted(
    place: str,
    visit: str,
    frames: Sequence[tuple[float, bytes]],
    feats: Sequence[Features],
    images: Sequence[Callable[[], np.ndarray | None]],
    config: VisionConfig,
) -> PreparedVisit:
    """A sweep whose frames are extracted already (a worker extracts a learn's frames as
    they arrive), pruned, with its headings and the camera measured; `images` load each
    frame, called only where a turn needs the whole image (a bare wall)."""
    headings = [float(h) for h, _ in frames]
    keep = keep_masks(
        [f.descriptors for f in feats], headings, config.match.threshold, config.score.step_deg
    )
    measured, camera = None, None
    if config.measures_turns:  # the configuration places keypoints by their bearing
        from vision.camera import estimate_hfov

        records = visit_records(place, visit, headings, images, feats, keep)
        measured = measure_headings(records, config.votes.hfov_deg)
        camera = estimate_hfov(records, config.votes.hfov_deg)
    return PreparedVisit(
        place, visit, headings, [d for _, d in frames], list(feats), keep, measured, camera
    )


def _same(image: np.ndarray) -> np.ndarray:
    return image


def held(image: np.ndarray) -> Callable[[], np.ndarray]:
    """A loader of a frame decoded already (a SetRecord's `image`)."""
    return partial(_same, image)


def measure_headings(records: Sequence[SetRecord], hfov_deg: float) -> MeasuredHeadings:
    """The visit's headings measured between its frames (`visit_records`)."""
    from vision import turns

    return MeasuredHeadings(hfov_deg, turns.METHOD, turns.visit_headings(records, hfov_deg))


def visit_records(
    place: str,
    visit: str,
    headings: Sequence[float],
    images: Sequence[Callable[[], np.ndarray | None]],
    feats: Sequence[Features],
    keep: Sequence[np.ndarray],
) -> list[SetRecord]:
    """A visit being written as the sets it will be, in heading order; `images` load its
    frames."""
    return [
        SetRecord(
            place,
            visit,
            float(headings[i]),
            feats[i].keypoints,
            feats[i].descriptors,
            keep[i],
            feats[i].width,
            feats[i].height,
            images[i],
        )
        for i in np.argsort(headings)
    ]
