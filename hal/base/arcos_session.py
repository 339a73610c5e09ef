"""Opening an ARCOS session: the port, baud detection, handshake, OPEN, CONFIG, ENABLE.

A mixin of hal.base.arcos.ArcosBase, split out to keep each file about one thing; it
runs on the driver's I/O thread (the only reader of the port), at connect and at every
reconnect.
"""

from __future__ import annotations

import contextlib
import errno
import time
from typing import TYPE_CHECKING, Any

import serial
import structlog

from hal.arcos import Cmd, OdometryIntegrator, factors_for
from hal.arcos.commands import HOSTBAUD_CODES
from hal.arcos.config import CONFIG_TYPE, ArcosConfig, parse_config
from hal.arcos.handshake import SessionOpen, read_packet, sync
from hal.arcos.sip import SIP_TYPES
from hal.base import serial_ports
from robotd.errors import (
    DeviceBusyError,
    DeviceNotFoundError,
    HalError,
    HalTimeoutError,
    ProtocolError,
)

if TYPE_CHECKING:
    import threading

    from hal.arcos import Packetizer, Sip
    from hal.arcos.sip import Identity
    from hal.arcos.url import ArcosUrl
    from hal.base import BaseInfo

log = structlog.get_logger("hal.base.arcos")

#: Three SIP cycles of the firmware default (100 ms), plus a little: the wait for the first
#: SIP after OPEN before OPEN is sent again (the SIP cycle is not known before CONFIG).
OPEN_PATIENCE_S = 0.35


class ArcosSession:
    """Session set-up for ArcosBase (uses its port, packetizer and state)."""

    _open_sent_at = 0.0
    _opens_sent = 0

    if TYPE_CHECKING:
        # What this mixin uses of ArcosBase, declared here: naming ArcosBase as the base
        # for type checking would make the two classes a cycle mypy cannot resolve.
        cfg: ArcosUrl
        _port: serial.SerialBase | None
        _cond: threading.Condition
        _pk: Packetizer
        _last_sip: Sip | None
        _last_sip_at: float
        _odo: OdometryIntegrator | None
        _pulse_s: float
        _stop_io: threading.Event
        _connect_timeout_s: float
        identity: Identity | None
        config: ArcosConfig | None
        baud: int | None
        sessions_closed: int

        def _close_port(self) -> None: ...
        def _dispatch(self, payload: bytes) -> None: ...
        def _info(self) -> BaseInfo: ...
        def _write(self, cmd: int, arg: int | None = None) -> None: ...

    def _open_port(self, baud: int) -> serial.SerialBase:
        kw: dict[str, Any] = {"baudrate": baud, "timeout": 0.02, "write_timeout": 1.0}
        if not self.cfg.tcp:
            kw["exclusive"] = True
        try:
            return serial.serial_for_url(self.cfg.port_url, **kw)
        except serial.SerialException as err:
            text = str(err)
            no = getattr(err, "errno", None)
            where = self.cfg.where
            if self.cfg.tcp:
                raise DeviceNotFoundError(
                    f"cannot connect to {where}: {text} "
                    "(is MobileSim/AMRISim or the emulator running?)"
                ) from err
            if no == errno.ENOENT or "No such file" in text:
                # A USB-serial adapter unplugged, or back under another name: say which
                # ports there are, so the right one (or its by-id name) can be picked.
                # pyserial's text only repeats the path twice more: it is left out.
                raise DeviceNotFoundError(
                    f"no serial port {where} ({serial_ports.not_found_hint(where)})"
                ) from err
            if no in serial_ports.BUSY_ERRNOS or "lock" in text:
                raise DeviceBusyError(
                    f"serial port {where} is {serial_ports.busy_hint(where)}: {text}"
                ) from err
            if no in serial_ports.DENIED_ERRNOS or "Permission" in text:
                raise DeviceBusyError(
                    f"serial port {where} refused: {serial_ports.denied_hint(where)}: {text}"
                ) from err
            raise HalError(f"cannot open {where}: {text}") from err

    def _candidate_bauds(self) -> list[int]:
        """Rates to try, the last one that worked first: after a HOSTBAUD switch, a
        session that is still open runs at the switched rate."""
        if self.cfg.tcp:
            return [9600]  # ignored by a socket
        rates = [self.baud] if self.baud else []
        rates += list(self.cfg.bauds)
        if self.cfg.switch_baud:
            rates.append(self.cfg.switch_baud)
        return list(dict.fromkeys(rates))

    def _check_cancel(self) -> None:
        if self._stop_io.is_set():
            raise HalError(f"connect to {self.cfg.where} cancelled: the base was closed")

    def _past(self, deadline: float, doing: str) -> None:
        if time.monotonic() >= deadline:
            raise HalTimeoutError(
                f"connecting to the robot on {self.cfg.where} took longer than "
                f"{self._connect_timeout_s or 5.0} s ({doing})"
            )

    def _establish(self, deadline: float) -> None:
        """Open the port, find the baud, handshake, OPEN, CONFIG, zero velocity, ENABLE.
        Every wait ends at `deadline` (HalTimeoutError) or when close() sets _stop_io."""
        self._close_port()
        with self._cond:
            self._last_sip = None
        tried: list[int] = []
        ident = None
        stuck = ""
        cancelled = self._stop_io.is_set
        for baud in self._candidate_bauds():
            self._check_cancel()  # never open the next port after close()
            port = self._open_port(baud)
            self._port = port
            tried.append(baud)
            with contextlib.suppress(serial.SerialException):
                # Every port class serial_for_url returns has it; the stubs' SerialBase not.
                port.reset_input_buffer()  # type: ignore[attr-defined]
            # Scanning rates, two silent SYNC0s mean "not this rate"; at one known rate we
            # keep trying longer, since on a noisy line a reply can be lost.
            tries = 2 if len(self._candidate_bauds()) > 1 else 6
            for _ in range(4):  # each still-open session costs one CLOSE and a new try
                try:
                    ident = sync(
                        port, self.cfg.sync_timeout_ms / 1000.0, deadline, tries, cancelled
                    )
                    break
                except SessionOpen:
                    self.sessions_closed += 1
                    log.warning(
                        "arcos.session_was_open", port=self.cfg.where, action="CLOSE and re-sync"
                    )
                    if self.cfg.tcp:  # AMRISim hangs up on CLOSE: dial again
                        self._close_port()
                        self._check_cancel()
                        port = self._port = self._open_port(baud)
                except ProtocolError as err:  # the deadline passed mid-handshake
                    stuck = str(err)
                    break
            self._check_cancel()
            if ident is not None:
                self.baud = None if self.cfg.tcp else baud
                break
            self._close_port()
            if time.monotonic() >= deadline:
                break
        if ident is None:
            rates = ", ".join(map(str, tried))
            if stuck:
                self._past(deadline, f"{stuck} at {rates} baud")
            late = "" if len(tried) == len(self._candidate_bauds()) else " before the timeout"
            if self.cfg.tcp:
                raise HalTimeoutError(
                    f"no reply to SYNC0 from {self.cfg.where}{late}: "
                    "is the simulator serving ARCOS on that port?"
                )
            # one rate asked for (baud=9600): a robot on at another rate answers nothing too
            other = "" if len(self._candidate_bauds()) > 1 else " (or at another rate: baud=auto)"
            raise HalTimeoutError(
                f"no reply to SYNC0 at {rates} baud on {self.cfg.where}{late}: is the robot on?"
                + other
            )
        self.identity = ident
        factors = factors_for(ident.subclass)
        if not factors.known:
            log.warning("arcos.unknown_subclass", subclass=ident.subclass, using="ARCOS mm units")
        self._odo = OdometryIntegrator(factors)
        assert self._port is not None
        port = self._port
        self._send_open()
        self.config = self._await_config(port, deadline)
        # Without CONFIG the firmware's watchdog is assumed to be the 2 s default, and the
        # PULSE stays within a quarter of it either way: one lost PULSE must not trip it.
        wd_ms = self.config.watchdog_ms if self.config and self.config.watchdog_ms else 2000
        self._pulse_s = min(self.cfg.pulse_ms / 1000.0, wd_ms / 4000.0)
        if self.cfg.switch_baud and not self.cfg.tcp:
            self._switch_baud(port, self.cfg.switch_baud, deadline)
        self._write(Cmd.ENABLE, 1)
        if self.cfg.rot_vel:
            self._write(Cmd.SETRV, self.cfg.rot_vel)
        if self.cfg.rot_accel:
            self._write(Cmd.SETRA, self.cfg.rot_accel)
            self._write(Cmd.SETRA, -self.cfg.rot_accel)
        self._last_sip_at = time.monotonic()
        self._await_motors(port, deadline)
        log.info(
            "arcos.connected",
            port=self.cfg.where,
            name=ident.name,
            subclass=ident.subclass,
            baud=self.baud,
            firmware=self._info().firmware,
            sessions_closed=self.sessions_closed,
        )

    def _send_open(self) -> None:
        self._open_sent_at = time.monotonic()
        self._opens_sent += 1
        self._write(Cmd.OPEN)
        # Zero velocity first thing in the session, before anything that could resume motion.
        self._write(Cmd.VEL, 0)
        self._write(Cmd.RVEL, 0)
        self._write(Cmd.CONFIG, 1)

    def _session_packet(
        self, port: serial.SerialBase, backlog: list[bytes], end: float
    ) -> bytes | None:
        """The next packet before `end` (at most 0.1 s away). OPEN is sent again when no
        SIP has come within three SIP cycles of it: on a noisy line it can be lost, and
        the robot then waits for it for ever."""
        self._check_cancel()
        left = min(end - time.monotonic(), 0.1)
        payload = read_packet(port, self._pk, max(0.0, left), backlog, self._stop_io.is_set)
        if self._last_sip is None and time.monotonic() - self._open_sent_at > OPEN_PATIENCE_S:
            log.warning("arcos.no_sip_after_open", port=self.cfg.where, action="OPEN again")
            self._send_open()
        return payload

    def _no_sip(self) -> HalTimeoutError:
        return HalTimeoutError(
            f"no SIP after OPEN from the robot on {self.cfg.where} within the connect "
            f"timeout of {self._connect_timeout_s or 5.0} s (OPEN sent {self._opens_sent} "
            "times): is the link noisy, or one-way?"
        )

    def _await_config(self, port: serial.SerialBase, deadline: float) -> ArcosConfig | None:
        """The CONFIG reply, or None (old firmware) once SIPs flow and 1 s has passed.
        Until the first SIP the wait is the connect deadline's: a robot whose session
        starts late (SIPs seconds behind OPEN) is slow, not absent."""
        backlog: list[bytes] = []
        start = time.monotonic()
        end = start + 1.0  # ARIA waits 1 s; P2OS before 1.4 never answers
        asked_again = False
        while self._last_sip is None or time.monotonic() < end:
            if self._last_sip is None and time.monotonic() >= deadline:
                raise self._no_sip()
            self._past(deadline, "waiting for the CONFIG reply")
            until = deadline if self._last_sip is None else min(end, deadline)
            payload = self._session_packet(port, backlog, until)
            if not asked_again and time.monotonic() - start > 0.5:
                self._write(Cmd.CONFIG, 1)  # the request or its reply may have been lost
                asked_again = True
            if payload is None:
                continue
            if payload[0] == CONFIG_TYPE:
                return parse_config(payload)
            self._dispatch(payload)
        log.warning(
            "arcos.no_config", port=self.cfg.where, note="old firmware? watchdog assumed 2000 ms"
        )
        return None

    def _await_motors(self, port: serial.SerialBase, deadline: float) -> None:
        """Wait for a SIP showing the motors on: 1 s from the first SIP (which may come
        as late as the connect deadline), ENABLE re-sent every 0.3 s."""
        backlog: list[bytes] = []
        end = deadline if self._last_sip is None else min(deadline, time.monotonic() + 1.0)
        asked = time.monotonic()
        while end - time.monotonic() > 0:
            had_sip = self._last_sip is not None
            payload = self._session_packet(port, backlog, end)
            if payload is not None:
                self._dispatch(payload)
            sip = self._last_sip
            if sip is not None and sip.motors_enabled:
                return
            if sip is not None and not had_sip:  # the first SIP: from now, 1 s for ENABLE
                end = min(deadline, time.monotonic() + 1.0)
            if time.monotonic() - asked > 0.3:  # ENABLE lost on a noisy line: ask again
                self._write(Cmd.ENABLE, 1)
                asked = time.monotonic()
        sip = self._last_sip
        if sip is None:
            raise self._no_sip()
        # Connected all the same: status() shows the motors off, and rotate_by says why.
        why = "e-stop pressed" if sip.estop else "no SIP shows them on"
        log.warning("arcos.motors_not_enabled", port=self.cfg.where, why=why)

    def _switch_baud(self, port: serial.SerialBase, rate: int, deadline: float) -> None:
        if not (self.config and self.config.can_change_baud):
            log.warning("arcos.baud_switch_unsupported", wanted=rate)
            return
        old = port.baudrate
        self._write(Cmd.HOSTBAUD, HOSTBAUD_CODES[rate])
        time.sleep(0.05)
        port.baudrate = rate
        self._pk.reset()
        self._write(Cmd.PULSE)
        backlog: list[bytes] = []
        end = min(deadline, time.monotonic() + 0.9)
        while time.monotonic() < end:
            self._check_cancel()
            p = read_packet(port, self._pk, min(0.1, end - time.monotonic()), backlog)
            if p is not None and p[0] in SIP_TYPES:
                self.baud = rate
                log.info("arcos.baud_switched", baud=rate)
                return
        port.baudrate = old  # as ARIA: no answer at the new rate, go back
        self._pk.reset()
        log.warning("arcos.baud_switch_failed", wanted=rate, staying=old)
