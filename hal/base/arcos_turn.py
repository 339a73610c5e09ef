"""Turning on the spot for the ARCOS backend: DHEAD, then HEAD re-sends, watching odometry.

A mixin of hal.base.arcos.ArcosBase, split out to keep each file about one thing; it
runs on the caller's thread and only writes commands (the I/O thread reads the SIPs).

The first command is DHEAD (relative). A correction, sent when the robot sits still short
of the target (the command was lost, or a turn longer than one DHEAD may carry finished a
chunk), is HEAD to the absolute target in the firmware's own heading frame. HEAD is
idempotent: when the first command is merely slow (a wireless bridge, a remote simulator)
and still in flight, the robot does not add the angle twice.
"""

from __future__ import annotations

import contextlib
import math
import time
from typing import TYPE_CHECKING

import structlog

from hal.arcos import Cmd
from robotd.errors import HalError, HalTimeoutError, SafetyStopError

if TYPE_CHECKING:
    import threading

    from hal.arcos.config import ArcosConfig
    from hal.arcos.url import ArcosUrl
    from hal.base import BaseStatus

log = structlog.get_logger("hal.base.arcos")

#: One DHEAD or HEAD turns at most this far: 180 or more would go the short way round.
MAX_STEP_DEG = 170.0
#: A correction that would move the robot less than about one THPOS count cannot help.
MIN_MOVE_DEG = 0.1


def _wrap(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


def _clamp(deg: float) -> float:
    return max(-MAX_STEP_DEG, min(MAX_STEP_DEG, deg))


class ArcosTurn:
    """rotate_by for ArcosBase (uses its SIP snapshots and its write path)."""

    if TYPE_CHECKING:
        # What this mixin uses of ArcosBase and Base (see ArcosSession for why).
        cfg: ArcosUrl
        config: ArcosConfig | None
        _motion_lock: threading.RLock
        _interrupts: int
        _estops: int
        _sip_seq: int
        _last_sip_at: float
        _closed: bool

        def _require_up(self) -> None: ...
        def link_down(self) -> str | None: ...
        def _next_sip(self, seq: int, timeout_s: float) -> int: ...
        def _heading(self) -> tuple[float, BaseStatus, float]: ...
        def _check_safe(self, st: BaseStatus) -> None: ...
        def _write(self, cmd: int, arg: int | None = None) -> None: ...
        def _interrupted_since(self, mark: int) -> bool: ...

    def _sip_s(self) -> float:
        return (self.config.get("sip_cycle_ms") or 100) / 1000.0 if self.config else 0.1

    def _rotate_by(self, angle_deg: float, timeout_s: float, tolerance_deg: float) -> BaseStatus:
        mark, estops = self._interrupts, self._estops
        try:
            return self._turn(angle_deg, timeout_s, tolerance_deg, mark)
        except BaseException:
            # Whatever ends a turn early (timeout, fault, stop() from another thread, a
            # link that went down, Ctrl-C) leaves the robot stopped. After an
            # emergency_stop() its E_STOP goes out again last, so this STOP cannot soften it.
            with contextlib.suppress(Exception):
                self._write(Cmd.STOP)
            if self._estops != estops:
                with contextlib.suppress(Exception):
                    self._write(Cmd.E_STOP)
            raise

    def _move(self, mark: int, cmd: int, arg: int) -> None:
        """Send a command that may set the robot moving, unless stop() or emergency_stop()
        came first. Under the motion lock they take to count themselves, so their STOP can
        never be overtaken on the wire by a command checked before it."""
        with self._motion_lock:
            if self._interrupted_since(mark):
                raise SafetyStopError("turn interrupted by stop() or emergency_stop()")
            self._write(cmd, arg)

    def _turn(
        self, angle_deg: float, timeout_s: float, tolerance_deg: float, mark: int
    ) -> BaseStatus:
        self._require_up()
        deadline = time.monotonic() + timeout_s
        seq = self._sip_seq
        if time.monotonic() - self._last_sip_at > 0.25:  # a fresh SIP, not a stale one
            seq = self._next_sip(seq, min(1.0, timeout_s))
        start, st, _ = self._heading()
        self._check_safe(st)
        if not st.motors_enabled:
            seq, st = self._enable_motors(mark, seq, deadline)
        target = start + angle_deg
        sent_at = -math.inf
        first = round(_clamp(angle_deg))
        if first != 0 and not st.moving:
            self._move(mark, Cmd.DHEAD, first)
            sent_at = time.monotonic()
        # A correction goes out when the robot sits still short of the target for this
        # long. HEAD being idempotent, one sent while the first command is still in
        # flight costs nothing.
        patience = max(0.4, 4 * self._sip_s())
        while True:
            seq = self._next_sip(seq, min(0.3, deadline - time.monotonic()))
            self._up_while_turning(angle_deg, start, sent_at > -math.inf)
            now_heading, st, fw_heading = self._heading()
            self._check_safe(st)
            if self._interrupted_since(mark):
                raise SafetyStopError("turn interrupted by stop() or emergency_stop()")
            if not st.motors_enabled:
                raise HalError(
                    f"the motors on the robot at {self.cfg.where} went off during the turn "
                    "(motor power switch? MOTORS button?)"
                )
            err = target - now_heading
            if abs(err) <= tolerance_deg and not st.moving:
                return st
            now = time.monotonic()
            if now >= deadline:
                raise HalTimeoutError(
                    f"turn of {angle_deg:+.1f} deg on {self.cfg.where} not done within "
                    f"{timeout_s} s "
                    f"({now_heading - start:+.1f} deg turned); the base was stopped"
                )
            if not st.moving and now - sent_at > patience:
                head = round(_wrap(fw_heading + _clamp(err)))
                if abs(_wrap(head - fw_heading)) < MIN_MOVE_DEG:
                    # HEAD takes whole degrees: this is as close as the firmware gets.
                    raise HalError(
                        f"turn of {angle_deg:+.1f} deg on {self.cfg.where} ended "
                        f"{err:+.2f} deg off and HEAD takes whole degrees: tolerance_deg="
                        f"{tolerance_deg} cannot be met here"
                    )
                self._move(mark, Cmd.HEAD, head)
                sent_at = now

    def _up_while_turning(self, angle_deg: float, start_deg: float, sent: bool) -> None:
        """HalError where the link went down mid-turn: the STOP sent after it may never
        reach the robot (a cable pulled), and ARCOS goes on to the commanded heading until
        its watchdog stops it for want of a packet (ARCOS.md 2.4)."""
        why = self.link_down()
        if why is None:
            return
        if not sent or self._closed:  # close() itself sends STOP, ENABLE 0 and CLOSE
            raise HalError(why)
        turned, _, _ = self._heading()
        wd_ms = (self.config.watchdog_ms if self.config else None) or 2000
        after = (
            f"the robot may go on turning until its watchdog (about {wd_ms / 1000:g} s) stops it"
        )
        if self.cfg.tcp:  # a serial bridge's robot has its watchdog, a simulator none
            after += "; MobileSim/AMRISim, which have none, finish the turn"
        raise HalError(
            f"{why}; the turn of {angle_deg:+.1f} deg was cut off"
            f" {turned - start_deg:+.1f} deg in, and the STOP sent may not have reached"
            f" the robot: {after}"
        )

    def _enable_motors(self, mark: int, seq: int, deadline: float) -> tuple[int, BaseStatus]:
        """ENABLE 1 and wait a few SIPs for FLAGS bit 0. Raises HalError naming the likely
        cause when the motors stay off (no motor power), rather than turning blind."""
        wait_s = max(0.5, 6 * self._sip_s())
        end = min(deadline, time.monotonic() + wait_s)
        self._move(mark, Cmd.ENABLE, 1)
        resent = False
        while True:
            seq = self._next_sip(seq, min(0.3, end - time.monotonic()))
            self._require_up()
            _, st, _ = self._heading()
            if st.motors_enabled:
                return seq, st
            self._check_safe(st)
            left = end - time.monotonic()
            if left <= 0:
                raise HalError(
                    f"the motors on the robot at {self.cfg.where} are disabled and ENABLE "
                    "did not turn them on (motor power switch off? press the MOTORS button)"
                )
            if not resent and left < wait_s / 2:  # ENABLE lost on a noisy line: once more
                self._move(mark, Cmd.ENABLE, 1)
                resent = True
