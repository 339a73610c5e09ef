"""Conversion factors per robot subclass (ARCOS.md §4.6), chosen from the SYNC2 reply."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ConvFactors:
    """How raw SIP units become physical ones."""

    subclass: str
    angle_rad: float = 2 * math.pi / 4096  # radians per THPOS count
    dist_mm: float = 1.0  # mm per XPOS/YPOS count
    vel_mm_s: float = 1.0  # mm/s per L/R VEL unit
    range_mm: float = 1.0  # mm per sonar count
    diff_rad_s: float = 0.0056  # rad/s per mm/s of (R-L)/2, when ROTVEL is absent
    vel2_div: float = 20.0
    known: bool = True

    @property
    def angle_deg(self) -> float:
        return math.degrees(self.angle_rad)


# ARIA's p2dx.p says AngleConvFactor 0.00153 but means 2*pi/4096 (0.001534); every other
# source uses 0.001534, so we take the exact value.
_TABLE = {
    "p2dx": ConvFactors("p2dx", dist_mm=0.84, range_mm=0.268),
    "p2de": ConvFactors("p2de", dist_mm=0.969, range_mm=0.268),
    "p2d8": ConvFactors("p2d8", dist_mm=0.485, range_mm=1.0),
    "p2d8+": ConvFactors("p2d8+", dist_mm=0.485, range_mm=1.0),
    "p3dx-sh": ConvFactors("p3dx-sh", dist_mm=1.0, range_mm=1.0),
}

KNOWN_SUBCLASSES = tuple(sorted(_TABLE))


def factors_for(subclass: str) -> ConvFactors:
    """Factors for the subclass a robot reported (case-insensitive, as ARIA lower-cases it).

    An unknown subclass gets ARCOS-native units (mm, 4096 counts per turn) with
    `known=False`, so the caller can warn that distances may be scaled wrongly.
    """
    key = subclass.strip().lower()
    if key in _TABLE:
        return _TABLE[key]
    return ConvFactors(key, known=False)
