"""The base connected at start-up, or, where it is absent or silent then, once it answers.

A robot PC boots with the robot switched off as often as not, and a USB-serial adapter
may be plugged in later. robotd starts all the same (its control socket up, jobs queued),
the base "not connected: <why>", and `BaseConnector` tries the connect again from a thread
of its own every RETRY_S until it answers; from then on the ARCOS driver reconnects by
itself after a lost link (hal.base.arcos). A job meanwhile waits for the base as after a
lost link, up to base.link_wait_s (robotd.base_link, robotd.sweep `_link_first`): the
driver says its link is down and that it recovers.

Only a device that is absent (no such port, nothing listening on TCP: DeviceNotFoundError)
or silent (no reply to SYNC0, the robot off: HalTimeoutError) is waited for, and only on a
base that reconnects by itself (`Base.link_recovers()`: not sim://, nor arcos reconnect=0).
Anything else is for a human (a port robotd may not open, a file that is no serial port,
a bad URL) and fails start-up as before: exit 1, or 2 for a setting.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import structlog

from hal.base import Base
from robotd.base_link import await_link
from robotd.errors import DeviceNotFoundError, HalError, HalTimeoutError

log = structlog.get_logger("robotd")

#: Between two connect tries. An absent port fails in a millisecond; a silent robot's try
#: takes its SYNC0 tries (4-7 s) on top, so a robot switched on is up within ~10 s.
RETRY_S = 2.0


def waits_for(base: Base, err: BaseException) -> bool:
    """Whether start-up goes on without the base after `err` from its first connect: the
    device absent or silent, on a base that reconnects by itself."""
    return isinstance(err, (DeviceNotFoundError, HalTimeoutError)) and base.link_recovers()


class BaseConnector:
    """Connects a base its first connect did not reach, in a thread, until it answers.
    `connect()` is the daemon's (it raises HalError where the base does not answer); `why`
    says why the base is not connected yet, None once it is."""

    def __init__(
        self,
        where: str,
        connect: Callable[[], object],
        why: str,
        stopped: threading.Event,
        retry_s: float = RETRY_S,
    ) -> None:
        self._where = where
        self._connect = connect
        self._stopped = stopped  # the daemon's shutdown: no try after it
        self._retry_s = retry_s
        self.why: str | None = why
        self._thread = threading.Thread(target=self._run, name="base-connect", daemon=True)

    def start(self) -> None:
        log.warning(
            "base_not_connected", base_url=self._where, error=self.why, retry_s=self._retry_s
        )
        self._thread.start()

    def _run(self) -> None:
        while not self._stopped.wait(self._retry_s):
            try:
                self._connect()
            except Exception as err:  # the thread's top loop: a failure is said, and tried again
                why = str(err) if isinstance(err, HalError) else f"{type(err).__name__}: {err}"
                if why != self.why:  # said once, not every RETRY_S for hours in the journal
                    log.warning("base_not_connected", base_url=self._where, error=why)
                self.why = why
                continue
            self.why = None
            log.info("base_connected", base_url=self._where)
            return

    def wait(
        self,
        base: Base,
        wait_s: float,
        check: Callable[[], None],
        publish: Callable[..., None],
        job_id: int,
    ) -> None:
        """Wait up to `wait_s` (base.link_wait_s) for the base to be connected, for job
        `job_id`, as a job waits after a lost link: said as base_link_lost, `check` run
        at every poll (an abort or cancel raises from it). HalError where it is not
        connected by then. Returns at once where it is connected."""
        why = self.why
        if why is None:
            return
        said = f"not connected: {why}"
        if not wait_s:
            raise HalError(f"base {said}; a job does not wait for it (base.link_wait_s = 0)")
        log.warning("base_link_wait", why=said, wait_s=wait_s)
        publish("base_link_lost", job_id=job_id, reason=said, wait_s=wait_s)
        # the driver's link_down() is None once its session is up, a moment before the
        # connect returns (and `why` is cleared): the link, not `why`, says it is in
        if not await_link(base, wait_s, check):
            raise HalError(
                f"base not connected: {self.why or why}; it did not answer within {wait_s:g} s"
                " (base.link_wait_s)"
            )

    def close(self, timeout_s: float = 3.0) -> None:
        """Wait up to `timeout_s` for the thread to end (after the daemon's shutdown and the
        base's close, which ends a connect in progress). Safe to call twice."""
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
