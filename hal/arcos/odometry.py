"""Odometry from SIP counters, with 15-bit x/y and 12-bit heading wrap handled as ARIA does.

ARIA never trusts the absolute counters: it takes the difference from the previous SIP,
corrects a jump of more than 0x1000 counts by one wrap (0x8000 for x/y), and integrates
the difference (ARCOS.md §4.5). Heading differences are folded into +-2048 of 4096 counts
per turn. The integrator also keeps the *unwrapped* heading (total degrees turned), which
is what a rotation needs to watch. The first SIP sets the start: x/y read as signed
15-bit values, heading as sent.
"""

from __future__ import annotations

import math

from hal.arcos.factors import ConvFactors


def _fold(delta: int, modulus: int) -> int:
    half = modulus // 2
    return (delta + half) % modulus - half


class OdometryIntegrator:
    """Feeds on (x_raw, y_raw, th_raw) from each SIP; holds the pose in mm and degrees."""

    def __init__(self, factors: ConvFactors) -> None:
        self.factors = factors
        self._last: tuple[int, int, int] | None = None
        self.x_mm = 0.0
        self.y_mm = 0.0
        self.heading_unwrapped_deg = 0.0
        self.samples = 0
        # counts per full turn follows from the factor (4096 for 2*pi/4096)
        self._th_mod = max(2, round(2 * math.pi / factors.angle_rad))

    def update(self, x_raw: int, y_raw: int, th_raw: int) -> None:
        x_raw &= 0x7FFF
        y_raw &= 0x7FFF
        f = self.factors
        if self._last is None:
            self.x_mm = _fold(x_raw, 0x8000) * f.dist_mm
            self.y_mm = _fold(y_raw, 0x8000) * f.dist_mm
            self.heading_unwrapped_deg = _fold(th_raw, self._th_mod) * f.angle_deg
        else:
            lx, ly, lth = self._last
            self.x_mm += _wrap_xy(x_raw - lx) * f.dist_mm
            self.y_mm += _wrap_xy(y_raw - ly) * f.dist_mm
            self.heading_unwrapped_deg += _fold(th_raw - lth, self._th_mod) * f.angle_deg
        self._last = (x_raw, y_raw, th_raw)
        self.samples += 1

    def reset(self) -> None:
        """Forget the previous sample (a new session may restart the counters)."""
        self._last = None

    @property
    def raw_heading_deg(self) -> float:
        """The heading as the firmware counts it (the last THPOS, in degrees): what HEAD
        is absolute to. Unlike the integrated heading it carries no rounding drift."""
        th = self._last[2] if self._last is not None else 0
        return _fold(th, self._th_mod) * self.factors.angle_deg

    @property
    def heading_deg(self) -> float:
        """Heading wrapped to [-180, 180)."""
        return (self.heading_unwrapped_deg + 180.0) % 360.0 - 180.0


def _wrap_xy(delta: int) -> int:
    # ARIA's rule: a jump beyond +-0x1000 counts is a wrap of the 15-bit counter.
    if delta > 0x1000:
        delta -= 0x8000
    elif delta < -0x1000:
        delta += 0x8000
    return delta
