"""A turn measured from two whole frames, for the steps of a sweep whose frames have too
few keypoints to measure it (a bare wall; vision.turns measures the others from keypoints).

Why it works: warped onto a cylinder about the vertical axis, a turn of a level camera is a
sideways shift of the image, which phase correlation of their gradient images finds to a
fraction of a pixel from the wall's edges and shading (cv2.phaseCorrelate). On the
thesis-like renders it measured 879 of the 1,688 steps SIFT could not (peak response >=
0.2), each within 0.13 deg.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import lru_cache

import cv2
import numpy as np

MIN_RESPONSE = 0.2  # phase correlation's peak: below it a bare wall's shift is a guess
TURN_IMAGE_WIDTH = 320  # larger frames are halved first: the shift is found to 0.05 px

# A frame's image, or what loads it when it is needed (a stored set's is in the database)
ImageSource = np.ndarray | Callable[[], np.ndarray | None] | None
# Two frames' turn images, each made when called (`TurnImages.pair`)
TurnImagePair = tuple[Callable[[], np.ndarray | None], Callable[[], np.ndarray | None]]


@lru_cache(maxsize=8)
def _cylinder_maps(
    width: int, height: int, hfov_deg: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """remap tables from a pinhole image to a cylinder about the camera's vertical axis,
    one column per (hfov / width) of azimuth; and that angle in degrees."""
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    step = math.radians(hfov_deg) / width
    az = (np.arange(width) - width / 2.0 + 0.5) * step
    rows = np.arange(height) - height / 2.0 + 0.5
    a, r = np.meshgrid(az, rows)
    map_x = (f * np.tan(a) + width / 2.0 - 0.5).astype(np.float32)
    map_y = (r / np.cos(a) + height / 2.0 - 0.5).astype(np.float32)
    window = cv2.createHanningWindow((width, height), cv2.CV_32F)
    return map_x, map_y, window, math.degrees(step)


def turn_image(image: np.ndarray, hfov_deg: float) -> np.ndarray:
    """The frame as phase correlation compares it: grey, at most TURN_IMAGE_WIDTH wide, on
    the cylinder, as gradient magnitude (edges, not brightness, which exposure changes)."""
    grey = grey_reduced(image)
    h, w = grey.shape
    map_x, map_y, _, _ = _cylinder_maps(w, h, hfov_deg)
    cyl = cv2.remap(grey.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR)
    return cv2.magnitude(cv2.Sobel(cyl, cv2.CV_32F, 1, 0), cv2.Sobel(cyl, cv2.CV_32F, 0, 1))


def phase_turn(
    a: np.ndarray, b: np.ndarray, hfov_deg: float, odometry_deg: float, max_error_deg: float = 3.0
) -> float | None:
    """How far (deg, CCW) the camera turned from turn image a to turn image b (`turn_image`),
    from the whole images' shift; None where the peak is weak or the shift is more than
    `max_error_deg` from the odometry's (a blank wall, no overlap)."""
    if a.shape != b.shape:
        return None
    h, w = a.shape
    _, _, window, deg_per_px = _cylinder_maps(w, h, hfov_deg)
    (dx, _), response = cv2.phaseCorrelate(a, b, window)
    # turning CCW moves the scene to the right in the image
    turn = float(dx) * deg_per_px
    if response < MIN_RESPONSE or abs(turn - odometry_deg) > max_error_deg:
        return None
    return turn


def image_of(source: ImageSource) -> np.ndarray | None:
    return source() if callable(source) else source


class TurnImages:
    """Turn images made when a step first needs them, at most once per frame."""

    def __init__(self, hfov_deg: float) -> None:
        self.hfov_deg = hfov_deg
        self._made: dict[int, np.ndarray | None] = {}

    def get(self, key: int, source: ImageSource) -> np.ndarray | None:
        if key not in self._made:
            img = image_of(source)
            self._made[key] = None if img is None else turn_image(img, self.hfov_deg)
        return self._made[key]

    def pair(self, i: int, a: ImageSource, j: int, b: ImageSource) -> TurnImagePair:
        """Frames i and j's turn images, each made only if `step_turn` asks for it."""
        return (lambda: self.get(i, a), lambda: self.get(j, b))

    def keep_only(self, keys: set[int]) -> None:
        for k in [k for k in self._made if k not in keys]:
            del self._made[k]


def grey_reduced(image: np.ndarray) -> np.ndarray:
    """The frame grey, halved until at most TURN_IMAGE_WIDTH wide: what a turn image is
    made from."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    while grey.shape[1] > TURN_IMAGE_WIDTH:
        grey = cv2.pyrDown(grey)
    return grey


def reduced(source: ImageSource) -> ImageSource:
    """An image as `turn_image` first reduces it, so its turn image is the same; a source
    that loads the image on demand stays as it is."""
    return grey_reduced(source) if isinstance(source, np.ndarray) else source
