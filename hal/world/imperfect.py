"""The imperfections a real robot and camera have, each a setting, all drawn from one seed.

Geometric (per sweep): a start heading that is not a multiple of 10 deg, a per-step
rotation error (normal, `rotation_sd_deg`, plus a constant `rotation_bias_deg`: a real
base under- or over-turns consistently), a small fixed camera tilt and roll (the mount).
Photometric (per frame): exposure and white-balance changes, sensor noise, motion blur
while moving, JPEG compression; and a constant exposure offset (`exposure_ev`, stops: a
dark or bright room, or a camera whose exposure was locked in other light), applied
before the 0-255 clip, so a brightened frame clips as a real sensor does.
`Imperfections.none()` turns everything off; the defaults are what a Pioneer with a cheap
webcam shows.

Everything random comes from a numpy Generator seeded by the caller, so runs repeat.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class Imperfections(BaseModel):
    """Settings; units in the names. Zero turns an effect off."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    random_start: bool = True  # start heading uniform in [0, 360), never a multiple of 10
    rotation_sd_deg: float = Field(default=1.0, ge=0)
    rotation_bias_deg: float = 0.3
    tilt_sd_deg: float = Field(default=0.7, ge=0)  # camera pitch, drawn once per sweep
    roll_sd_deg: float = Field(default=0.7, ge=0)
    exposure_sd_ev: float = Field(default=0.15, ge=0)  # per frame, in stops
    # every frame, in stops (-3: 1/8 the light); 0 leaves the frames as they were
    exposure_ev: float = Field(default=0.0, ge=-10, le=10)
    white_balance_sd: float = Field(default=0.03, ge=0)  # per-channel gain spread
    noise_sd: float = Field(default=2.0, ge=0)  # grey levels (of 255), Gaussian
    motion_blur_px: float = Field(default=9.0, ge=0)  # horizontal blur length while moving
    jpeg_quality: int = Field(default=85, ge=0, le=100)  # 0: no JPEG round trip

    @classmethod
    def none(cls) -> Imperfections:
        """A perfect robot and camera."""
        return cls(
            random_start=False,
            rotation_sd_deg=0,
            rotation_bias_deg=0,
            tilt_sd_deg=0,
            roll_sd_deg=0,
            exposure_sd_ev=0,
            white_balance_sd=0,
            noise_sd=0,
            motion_blur_px=0,
            jpeg_quality=0,
        )


@dataclass(frozen=True)
class SweepPlan:
    """A sweep's true geometry: start heading (deg, in the frame the caller gives headings
    in), true heading of each frame, and the camera's fixed pitch and roll (deg)."""

    start_heading_deg: float
    headings_deg: list[float]
    pitch_deg: float
    roll_deg: float


def start_heading(rng: np.random.Generator, imp: Imperfections) -> float:
    """A start heading in [0, 360): 0 for a perfect robot, else never within 1 deg of a
    multiple of 10 (so a query never lines up with the stored sweep by luck)."""
    if not imp.random_start:
        return 0.0
    while True:
        h = float(rng.uniform(0.0, 360.0))
        if 1.0 <= h % 10.0 <= 9.0:
            return h


def plan_sweep(
    rng: np.random.Generator, imp: Imperfections, steps: int = 36, step_deg: float = 10.0
) -> SweepPlan:
    """True headings of a sweep commanded as `steps` turns of `step_deg` from its start."""
    h = start_heading(rng, imp)
    start = h
    headings = []
    for _ in range(steps):
        headings.append(round(h % 360.0, 4))
        err = imp.rotation_bias_deg + (
            rng.normal(0.0, imp.rotation_sd_deg) if imp.rotation_sd_deg else 0.0
        )
        h += step_deg + err
    pitch = float(rng.normal(0.0, imp.tilt_sd_deg)) if imp.tilt_sd_deg else 0.0
    roll = float(rng.normal(0.0, imp.roll_sd_deg)) if imp.roll_sd_deg else 0.0
    return SweepPlan(round(start, 4), headings, round(pitch, 4), round(roll, 4))


def apply_photometric(
    img: np.ndarray, rng: np.random.Generator, imp: Imperfections, moving: bool = False
) -> np.ndarray:
    """`img` (BGR uint8) as the camera delivers it: exposure (the offset and the jitter),
    white balance, motion blur (only when `moving`), noise, the clip to 0-255, then a JPEG
    round trip."""
    out = img.astype(np.float32)
    gain = np.ones(3, dtype=np.float32)
    if imp.exposure_ev:  # draws nothing: the random stream is that of an offset of 0
        gain *= np.float32(2.0**imp.exposure_ev)
    if imp.exposure_sd_ev:
        gain *= np.float32(2.0 ** rng.normal(0.0, imp.exposure_sd_ev))
    if imp.white_balance_sd:
        gain *= (1.0 + rng.normal(0.0, imp.white_balance_sd, 3)).astype(np.float32)
    out *= gain
    if moving and imp.motion_blur_px >= 2:
        n = round(imp.motion_blur_px)
        kernel = np.full((1, n), 1.0 / n, dtype=np.float32)
        out = np.asarray(cv2.filter2D(out, -1, kernel, borderType=cv2.BORDER_REFLECT))
    if imp.noise_sd:
        out += rng.normal(0.0, imp.noise_sd, out.shape).astype(np.float32)
    res = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    if imp.jpeg_quality:
        ok, buf = cv2.imencode(".jpg", res, [cv2.IMWRITE_JPEG_QUALITY, imp.jpeg_quality])
        if ok:
            res = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return cast(np.ndarray, res)
