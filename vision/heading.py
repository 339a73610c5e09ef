"""Heading estimate: where the robot points, in the frame of the matched stored sweep.

Each query frame's best-scoring stored heading (of the best place's best visit) gives one
offset stored - query; the robust circular mean of those offsets, weighted by the scores,
turns the robot's odometry heading into a heading in the stored sweep's frame.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def circular_mean_deg(angles_deg: Sequence[float], weights: Sequence[float] | None = None) -> float:
    a = np.radians(np.asarray(angles_deg, dtype=np.float64))
    w = np.ones_like(a) if weights is None else np.asarray(weights, dtype=np.float64)
    return float(np.degrees(np.arctan2((w * np.sin(a)).sum(), (w * np.cos(a)).sum())) % 360.0)


def wrap180(angle_deg: float) -> float:
    """Angle folded into [-180, 180)."""
    return float((angle_deg + 180.0) % 360.0 - 180.0)


def robust_offset(
    offsets_deg: Sequence[float], weights: Sequence[float], inlier_deg: float = 15.0
) -> float | None:
    """Weighted circular mean of the offsets that agree (within `inlier_deg`) with the
    best-supported one; None without any."""
    if not offsets_deg:
        return None
    off = np.asarray(offsets_deg, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    # support of each candidate = weight of the offsets within inlier_deg of it
    d = np.abs((off[:, None] - off[None, :] + 180.0) % 360.0 - 180.0)
    support = (w[None, :] * (d <= inlier_deg)).sum(axis=1)
    centre = off[int(np.argmax(support))]
    inl = np.abs((off - centre + 180.0) % 360.0 - 180.0) <= inlier_deg
    return circular_mean_deg(off[inl], w[inl])
