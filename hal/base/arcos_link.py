"""The ARCOS link going down and coming back: what the I/O thread does as SIPs stop, as a
reconnect try fails and as one succeeds, keeping why the link is down (link_down() says
it) and logging a reconnect that keeps failing without flooding the journal.

A mixin of hal.base.arcos.ArcosBase, split out to keep each file about one thing; it
runs on the driver's I/O thread.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import structlog

from robotd.errors import HalError

if TYPE_CHECKING:
    import threading

    from hal.arcos import OdometryIntegrator
    from hal.arcos.url import ArcosUrl

log = structlog.get_logger("hal.base.arcos")

#: While a reconnect keeps failing the same way, arcos.reconnect_failed is logged this
#: often (seconds), with the count since the last line; a new error is logged at once.
RECONNECT_LOG_EVERY_S = 60.0


class ArcosLink:
    """Link loss and reconnect bookkeeping for ArcosBase (uses its state and port)."""

    # Why the link is down (link_down() says it), and reconnect_failed's log state.
    _down_why = ""
    _failed_tries = 0
    _failed_logged = ""
    _failed_since = 0.0
    _failed_log_at = 0.0
    _failed_repeats = 0
    reconnect_log_every_s = RECONNECT_LOG_EVERY_S  # tests: shorter

    if TYPE_CHECKING:
        # What this mixin uses of ArcosBase and Base (see ArcosSession for why).
        cfg: ArcosUrl
        _cond: threading.Condition
        _stop_io: threading.Event
        _up: bool
        _closed: bool
        _odo: OdometryIntegrator | None
        reconnects: int

        def _quiet_stop(self) -> None: ...
        def _close_port(self) -> None: ...

    def _link_lost(self, why: str) -> None:
        with self._cond:
            self._up = False
            self._down_why = f"lost: {why}"  # until a reconnect try says more
            self._cond.notify_all()
        log.error("arcos.link_lost", port=self.cfg.where, why=why, reconnect=self.cfg.reconnect)
        # SIPs stopped, but our commands may still reach the robot (a failed RX line, a
        # noisy link): stop whatever it was doing before giving the link up.
        self._quiet_stop()
        if not self.cfg.reconnect:
            self._stop_io.set()
        self.reconnects += 1
        if self.cfg.tcp:
            self._close_port()
        if self._odo is not None:
            self._odo.reset()

    def _reconnect_failed(self, error: str) -> None:
        """Keep why the last reconnect failed (link_down() says it), and log it when it
        changes, then once every reconnect_log_every_s with a count: a robot left unplugged
        fails a try every 2 s, which would be 43,000 lines a day."""
        now = time.monotonic()
        self._failed_tries += 1
        self._down_why = error
        if error != self._failed_logged:
            self._failed_logged, self._failed_since, self._failed_repeats = error, now, 0
            self._failed_log_at = now
            log.warning("arcos.reconnect_failed", port=self.cfg.where, error=error)
            return
        self._failed_repeats += 1
        if now - self._failed_log_at >= self.reconnect_log_every_s:
            log.warning(
                "arcos.reconnect_failed", port=self.cfg.where, error=error,
                repeats=self._failed_repeats, since_s=round(now - self._failed_since),
            )  # fmt: skip
            self._failed_log_at, self._failed_repeats = now, 0

    def _link_up(self) -> None:
        """The session is set up: the link is up, and a reconnect that failed before says so."""
        with self._cond:
            self._up = True
            self._down_why = ""
            self._cond.notify_all()
        if self._failed_tries:
            log.info(
                "arcos.reconnected",
                port=self.cfg.where,
                failed_tries=self._failed_tries,
            )
        self._failed_tries, self._failed_logged = 0, ""

    def _connect_failure(self, err: Exception) -> HalError:
        """`err` as a robotd error: foreign exceptions from the port are translated."""
        if self._closed or self._stop_io.is_set():
            return HalError(f"connect to {self.cfg.where} cancelled: the base was closed")
        if isinstance(err, HalError):
            return err
        out = HalError(f"connecting to the robot on {self.cfg.where} failed: {err}")
        out.__cause__ = err
        return out
