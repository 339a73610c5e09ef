"""A base link lost under a sweep: waited out, so a pulled cable or a controller reset costs
the sweep's frames so far, not the job.

The ARCOS driver reconnects by itself (hal.base.arcos) and says meanwhile why its link is
down (`Base.link_down()`). A sweep cannot go on from where it was: the new session's
odometry may start again at zero (AMRISim's does; a controller reset does), so the frames
after it could not be told apart from a turn. The sweep starts again from its first frame
instead, under a new sweep id (the worker answers a seq it holds with the reply it gave).

The same holds across a robotd restart: a robot power-cycled (or pushed round by hand)
while robotd was down counts from zero again, and a resumed sweep's frames would be stored
off their true headings by the jump, without a word. `odometry_gap` tells it from the
spooled frames' odometry, and the sweep starts again (robotd.sweep).
"""

from __future__ import annotations

import time
from collections.abc import Callable

from hal.base import Base
from robotd.errors import HalError, SafetyStopError
from robotd.headings import wrap_deg

Pose = tuple[float, float, float]  # odometry (x_mm, y_mm, heading_deg)

# Beyond the turn's tolerance: a turn robotd was killed in is ended by the firmware alone
# (a heading command it holds), and a few SIPs' rounding. A power cycle jumps by far more.
ODOMETRY_SLACK_DEG = 2.0
# The robot only turns on the spot in a sweep: its x/y drift by a few mm a turn at most.
ODOMETRY_MOVED_MM = 50.0


class BaseLinkLost(HalError):
    """The base's link went down under a sweep, and may be back already: no call failed
    (it went while a frame was grabbed), but the odometry may have started again."""


def check_link(base: Base, losses: int) -> None:
    """BaseLinkLost where the base's link went down since it had lost it `losses` times."""
    if base.link_losses() != losses:
        raise BaseLinkLost(base.link_down() or "the link to the base went down and came back")


def lost_link(base: Base, err: HalError) -> str | None:
    """Why `err` came from the base's link going down (the driver reconnecting), or None
    for any other error: a safety stop, a camera's, a turn that timed out on a live link."""
    if isinstance(err, SafetyStopError) or not base.link_recovers():
        return None
    if isinstance(err, BaseLinkLost):
        return str(err)
    return base.link_down()


def await_link(
    base: Base,
    wait_s: float,
    check: Callable[[], None],
    clock: Callable[[], float] = time.monotonic,
    poll_s: float = 0.1,
) -> bool:
    """Wait up to `wait_s` for the base's link to be up again; True once it is. `check` runs
    at every poll (an abort or cancel raises from it; the watchdog is fed)."""
    deadline = clock() + wait_s
    while True:
        check()
        if base.link_down() is None:
            return True
        if clock() >= deadline:
            return False
        time.sleep(min(poll_s, max(0.0, deadline - clock())))


def odometry_gap(
    now: Pose,
    last: Pose | None,
    last_heading_deg: float,
    next_heading_deg: float | None,
    tolerance_deg: float,
    what: str,
) -> str | None:
    """Why the base's odometry `now` does not carry on from the resumed sweep's newest
    spooled frame (`what`, e.g. "frame 13"), or None where it does. The robot is where
    that frame was taken (`last`, or only its heading `last_heading_deg` where the spool
    holds no odometry), or on its turn towards the next frame's heading `next_heading_deg`
    (None: no frame is left to take), within `tolerance_deg` + ODOMETRY_SLACK_DEG; it has
    not moved ODOMETRY_MOVED_MM; and it does not read (0, 0, 0) where that frame did not,
    as a controller booted again does before it turns."""
    x, y, heading = now
    off_deg = _off_arc_deg(heading, last_heading_deg, next_heading_deg)
    moved_mm = 0.0 if last is None else ((x - last[0]) ** 2 + (y - last[1]) ** 2) ** 0.5
    booted = now == (0.0, 0.0, 0.0) and last is not None and last != (0.0, 0.0, 0.0)
    if (
        off_deg <= tolerance_deg + ODOMETRY_SLACK_DEG
        and moved_mm <= ODOMETRY_MOVED_MM
        and not booted
    ):
        return None
    was = (
        f"heading {last_heading_deg:.1f} deg"
        if last is None
        else f"x {last[0]:.0f} mm, y {last[1]:.0f} mm, heading {last[2]:.1f} deg"
    )
    return (
        "the robot's odometry does not continue the spooled frames (power-cycled, or moved"
        f" by hand?): it reads x {x:.0f} mm, y {y:.0f} mm, heading {heading:.1f} deg; {what}"
        f" was taken at {was}"
        + ("" if next_heading_deg is None else f", the next at heading {next_heading_deg:.1f} deg")
    )


def _off_arc_deg(heading_deg: float, from_deg: float, to_deg: float | None) -> float:
    """How far (deg) `heading_deg` is from the shorter arc between `from_deg` and `to_deg`
    (the way a sweep's turn goes, robotd.sweep turning by the wrapped difference); from
    `from_deg` alone where `to_deg` is None. 0 on it."""
    span = 0.0 if to_deg is None else wrap_deg(to_deg - from_deg)
    d = wrap_deg(heading_deg - from_deg)
    if min(0.0, span) <= d <= max(0.0, span):
        return 0.0
    return min(abs(d), abs(wrap_deg(d - span)))
