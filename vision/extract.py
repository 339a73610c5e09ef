"""SIFT extraction through OpenCV.

Keypoints come back as a float32 array (N, 6): x, y, size, angle, response, octave;
descriptors as uint8 (N, 128) exactly as OpenCV computes them (their Euclidean length is
~512; matching normalises them, see vision.match.unit_descriptors).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from robotd.errors import DatasetError
from vision.config import ExtractConfig

KP_FIELDS = ("x", "y", "size", "angle", "response", "octave")


@dataclass(frozen=True)
class Features:
    """The keypoints and descriptors of one image."""

    keypoints: np.ndarray  # float32 (N, 6)
    descriptors: np.ndarray  # uint8 (N, 128)
    width: int
    height: int

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


@lru_cache(maxsize=8)
def _sift(cfg: ExtractConfig) -> cv2.SIFT:
    return cv2.SIFT.create(
        nfeatures=cfg.n_features,
        nOctaveLayers=cfg.n_octave_layers,
        contrastThreshold=cfg.contrast_threshold,
        edgeThreshold=cfg.edge_threshold,
        sigma=cfg.sigma,
    )


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 grayscale of a BGR, BGRA or gray ((h, w) or (h, w, 1)) image. DatasetError
    (a ValueError) for an empty image, another shape, or values that are not whole numbers
    0-255 (a 16-bit or 0-1 float frame would otherwise be wrapped or crushed to black
    unseen)."""
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (3, 4))):
        raise DatasetError(f"expected a gray, BGR or BGRA image, got shape {image.shape}")
    if image.size == 0:
        raise DatasetError(f"empty image (shape {image.shape})")
    if image.dtype != np.uint8:
        image = _uint8(image)
    if image.ndim == 2:
        return image
    code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
    return cv2.cvtColor(image, code)


def _uint8(image: np.ndarray) -> np.ndarray:
    """The image as uint8 where its values are whole numbers 0-255 (a lossless `astype`)."""
    if image.dtype.kind not in "biuf":
        raise DatasetError(f"expected a uint8 image, got dtype {image.dtype}")
    if image.dtype.kind == "f" and not np.isfinite(image).all():
        raise DatasetError("image holds NaN or infinite values")
    lo, hi = float(image.min()), float(image.max())
    if lo < 0 or hi > 255 or (image.dtype.kind == "f" and not (image == np.rint(image)).all()):
        raise DatasetError(
            f"expected 8-bit values 0-255, got {image.dtype} from {lo:g} to {hi:g} "
            "(convert the frame to uint8 first)"
        )
    return image.astype(np.uint8)


def decode(data: bytes, name: str = "image") -> np.ndarray:
    """Decode JPEG/PNG bytes to BGR; DatasetError naming `name` if they do not decode."""
    arr = np.frombuffer(data, dtype=np.uint8)
    image = cv2.imdecode(arr, cv2.IMREAD_COLOR) if arr.size else None
    if image is None:
        raise DatasetError(f"{name}: not a decodable JPEG/PNG image")
    return image


def extract(image: np.ndarray, cfg: ExtractConfig | None = None) -> Features:
    """SIFT keypoints and descriptors of `image` (BGR or gray uint8)."""
    return extract_all(image, [cfg or ExtractConfig()])[0]


def extract_all(image: np.ndarray, cfgs: Sequence[ExtractConfig]) -> list[Features]:
    """`extract(image, cfg)` for each of `cfgs`, detecting once for all configurations that
    differ only in how keypoints are described (`upright`, `root_sift`), or in
    `normalise` where it leaves this frame as it is: detection is about two thirds of the
    time."""
    gray = to_gray(image)
    seen: dict[tuple[str, int, float], np.ndarray] = {}
    found: dict[ExtractConfig, tuple[np.ndarray, float, tuple[cv2.KeyPoint, ...]]] = {}
    out = []
    for cfg in cfgs:
        how = (cfg.normalise, cfg.dark_high_grey, cfg.dark_mean_grey)
        if how not in seen:
            seen[how] = normalise(gray, cfg)
        # a frame left as it is detects as without `normalise` (`thesis` beside `default`)
        plain = _PLAIN if seen[how] is gray else {}
        detector = cfg.model_copy(update={"upright": False, "root_sift": False, **plain})
        if detector not in found:
            found[detector] = _detect(seen[how], cfg)
        out.append(_describe(*found[detector], cfg, gray.shape))
    return out


_PLAIN = {k: getattr(ExtractConfig(), k) for k in ("normalise", "dark_high_grey", "dark_mean_grey")}


def grey_stats(gray: np.ndarray) -> tuple[int, int, float]:
    """The 0.5th and 99.5th percentile grey of a uint8 image and its mean grey, from a
    256-bin histogram (about 0.2 ms a 320x240 frame): the q-th percentile is the least
    grey g with at least a share q of the pixels at g or darker."""
    hist = np.bincount(gray.ravel(), minlength=256)
    n = int(gray.size)
    cdf = np.cumsum(hist)
    lo, hi = (int(np.searchsorted(cdf, q * n)) for q in (0.005, 0.995))
    mean = float(hist @ np.arange(256)) / n
    return lo, hi, mean


def is_dark(gray: np.ndarray, cfg: ExtractConfig) -> bool:
    """Whether `extract.normalise` 'dark' stretches this uint8 frame: its 99.5th percentile
    grey below `dark_high_grey`, or its mean below `dark_mean_grey`."""
    _, hi, mean = grey_stats(gray)
    return _dark(hi, mean, cfg)


def _dark(hi: int, mean: float, cfg: ExtractConfig) -> bool:
    return hi < cfg.dark_high_grey or mean < cfg.dark_mean_grey


def normalise(gray: np.ndarray, cfg: ExtractConfig) -> np.ndarray:
    """The uint8 frame SIFT is given under `cfg.normalise`: as it is ('none', or 'dark'
    for a frame that is not dark), or its 0.5th-99.5th percentile grey stretched linearly
    to 0-255, clipped beyond ('stretch', or 'dark' for a dark frame). SIFT's contrast
    threshold is absolute, so three stops under-exposed it finds no keypoints at all; a
    frame of one grey is left as it is."""
    if cfg.normalise == "none":
        return gray
    lo, hi, mean = grey_stats(gray)
    if hi <= lo or (cfg.normalise == "dark" and not _dark(hi, mean, cfg)):
        return gray
    lut = np.clip(np.rint((np.arange(256) - lo) * (255.0 / (hi - lo))), 0, 255).astype(np.uint8)
    return cv2.LUT(gray, lut)


def _detect(
    gray: np.ndarray, cfg: ExtractConfig
) -> tuple[np.ndarray, float, tuple[cv2.KeyPoint, ...]]:
    """The image SIFT sees (downscaled if `max_side_px` says so), its scale, its keypoints."""
    h, w = gray.shape
    scale = 1.0
    if cfg.max_side_px and max(h, w) > cfg.max_side_px:
        scale = cfg.max_side_px / max(h, w)
        gray = cv2.resize(gray, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
    return gray, scale, tuple(_sift(cfg).detect(gray, None))


def _describe(
    gray: np.ndarray,
    scale: float,
    kps: Sequence[cv2.KeyPoint],
    cfg: ExtractConfig,
    shape: tuple[int, ...],
) -> Features:
    h, w = shape[:2]
    if cfg.upright:
        # The camera does not roll: one orientation per location, so a feature is described
        # the same way in every frame (and duplicates at other angles disappear). New
        # keypoints: the detected ones may be described another way too.
        seen: dict[tuple[float, float, float], cv2.KeyPoint] = {}
        for k in kps:
            seen.setdefault((round(k.pt[0], 2), round(k.pt[1], 2), round(k.size, 2)), k)
        kps = tuple(
            cv2.KeyPoint(k.pt[0], k.pt[1], k.size, 0.0, k.response, k.octave, k.class_id)
            for k in seen.values()
        )
    kps, desc = _sift(cfg).compute(gray, kps) if kps else ((), None)
    if desc is None or not len(kps):
        return Features(np.zeros((0, 6), np.float32), np.zeros((0, 128), np.uint8), w, h)
    kp = np.array(
        [
            (k.pt[0] / scale, k.pt[1] / scale, k.size / scale, k.angle, k.response, k.octave)
            for k in kps
        ],
        dtype=np.float32,
    )
    if cfg.root_sift:
        # RootSIFT (Arandjelovic & Zisserman 2012): L1-normalise, square-root; stored as
        # uint8 scaled so the unit-normalised vector is what matching sees.
        d = desc.astype(np.float32)
        d /= d.sum(axis=1, keepdims=True) + 1e-7
        desc = np.sqrt(d) * 255.0
    descriptors = np.clip(np.rint(desc), 0, 255).astype(np.uint8)
    return Features(kp, descriptors, w, h)
