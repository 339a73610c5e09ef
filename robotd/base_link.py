"""A base link lost under a sweep: waited out, so a pulled cable or a controller reset costs
the sweep's frames so far, not the job.

The ARCOS driver reconnects by itself (hal.base.arcos) and says meanwhile why its link is
down (`Base.link_down()`). A sweep cannot go on from where it was: the new session's
odometry may start again at zero (AMRISim's does; a controller reset does), so the frames
after it could not be told apart from a turn. The sweep starts again from its first frame
instead, under a new sweep id (the worker answers a seq it holds with the reply it gave).
"""

from __future__ import annotations

import time
from collections.abc import Callable

from hal.base import Base
from robotd.errors import HalError, SafetyStopError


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
