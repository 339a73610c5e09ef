"""Heading arithmetic for turns measured by the odometry, in degrees.

A heading read from the base is wrapped to [-180, 180) (`wrap_deg`), so the change over a
turn says how far the robot turned only up to whole turns: `turned_deg` reads a finished
rotate's turn near its command (a full turn is 360, not 0), `turned_so_far_deg` how much of
one a crash or shutdown cut short had made, so a resumed rotate turns only what is left.
"""

from __future__ import annotations


def wrap_deg(a: float) -> float:
    """`a` wrapped to [-180, 180)."""
    return (a + 180.0) % 360.0 - 180.0


def turned_deg(commanded_deg: float, heading_change_deg: float) -> float:
    """The turn a rotate made, unwrapped: the odometry's heading change (wrapped to a
    half turn either way) plus the whole turns that bring it nearest `commanded_deg`, so
    a full turn reads 360, not 0, and 270 reads 270, not -90. Exact while the turn ended
    within half a turn of the command (rotate_by returns within `tolerance_deg` of it)."""
    return commanded_deg + wrap_deg(heading_change_deg - commanded_deg)


def turned_so_far_deg(commanded_deg: float, heading_change_deg: float) -> float:
    """How much of a turn of `commanded_deg` (within [-360, 360]) was made when the heading
    changed by `heading_change_deg`: the whole turns added that bring it nearest the
    commanded range (0 to the command), the lesser where two fit (a full turn not begun)."""
    lo, hi = min(0.0, commanded_deg), max(0.0, commanded_deg)
    cands = [wrap_deg(heading_change_deg) + 360.0 * k for k in range(-2, 3)]
    return min(cands, key=lambda c: (max(lo - c, 0.0, c - hi), abs(c)))
