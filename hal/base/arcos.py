"""The ARCOS backend: a Pioneer (P2OS/AROS/ARCOS firmware) over serial, or MobileSim/
AMRISim (or hal.arcos_emulator) over TCP, both through pyserial's serial_for_url.

    arcos:///dev/ttyS0?baud=auto&switch_baud=38400
    arcos+tcp://127.0.0.1:8101

(options: hal.arcos.url). One I/O thread owns the port: it runs the handshake (baud
detection, CLOSE and re-sync of a still-open session), then reads SIPs, sends a PULSE
every ~300 ms, and when SIPs stop (unplugged cable, dropped TCP, controller reset) it
reconnects - sending STOP before every SYNC0 and zero velocity right after OPEN, so the
firmware's "resume the last motion" cannot send the robot off (hal.base.arcos_link keeps
why the link is down and logs the reconnect tries). After OPEN it asks for CONFIG (watchdog
period, firmware), picks conversion factors from the subclass, and ENABLEs the motors (they
are off after every connect). Turning (hal.base.arcos_turn) is DHEAD, then HEAD
corrections, while watching odometry. `close()` sends STOP, ENABLE 0 and CLOSE;
`install_signal_handlers()` makes SIGTERM do the same from the I/O thread (the handler
itself only sets a flag).
"""

from __future__ import annotations

import atexit
import contextlib
import math
import signal
import threading
import time
import weakref

import serial
import structlog

from hal.arcos import Cmd, OdometryIntegrator, Packetizer, Sip, encode_command, frame
from hal.arcos.config import ArcosConfig
from hal.arcos.handshake import drain
from hal.arcos.sip import SIP_TYPES, Identity, parse_sip
from hal.arcos.url import parse_arcos_url
from hal.base import Base, BaseInfo, BaseStatus, Pose
from hal.base.arcos_link import ArcosLink
from hal.base.arcos_session import ArcosSession
from hal.base.arcos_turn import ArcosTurn
from robotd.errors import HalError, HalTimeoutError, ProtocolError, SafetyStopError

log = structlog.get_logger(__name__)

_shutdown = threading.Event()
_live: weakref.WeakSet[ArcosBase] = weakref.WeakSet()


def install_signal_handlers(signals: tuple[int, ...] = (signal.SIGTERM,)) -> None:
    """On these signals every open ArcosBase stops the robot, disables the motors and
    sends CLOSE (from its own I/O thread). Call from the main thread; the handler only
    sets a flag, which `shutdown_requested()` also reports to the caller's main loop."""
    for sig in signals:
        signal.signal(sig, lambda *_: _shutdown.set())


def shutdown_requested() -> bool:
    return _shutdown.is_set()


@atexit.register
def _close_all() -> None:
    # A clean disconnect also when the program ends by Ctrl-C or falls off its end.
    for base in list(_live):
        with contextlib.suppress(Exception):
            base.close()


class ArcosBase(ArcosSession, ArcosTurn, ArcosLink, Base):
    """An ARCOS robot. Thread-safe: status() from anywhere, one motion call at a time."""

    def __init__(self, url: str) -> None:
        super().__init__(url)
        self.cfg = parse_arcos_url(url)
        self._port: serial.SerialBase | None = None
        self._wlock = threading.Lock()
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._stop_io = threading.Event()
        self._up = False
        self._connect_error: BaseException | None = None
        self._connected_once = threading.Event()
        self._last_sip: Sip | None = None
        self._snapshot: BaseStatus | None = None
        self._sip_seq = 0
        self._heading_unwrapped = 0.0
        self._last_sip_at = 0.0
        self._last_tx = 0.0
        self._pk = Packetizer()
        self._odo: OdometryIntegrator | None = None
        self.identity: Identity | None = None
        self.config: ArcosConfig | None = None
        self.baud: int | None = None
        self.reconnects = 0
        self.sessions_closed = 0
        self.keepalive_paused = False  # tests: go silent to trip the robot's watchdog
        self._pulse_s = self.cfg.pulse_ms / 1000.0
        self._connect_timeout_s = 0.0
        self._dying: threading.Thread | None = None
        self._fw_heading_deg = 0.0
        self._estops = 0  # emergency stops so far: a turn they end repeats E_STOP last

    # --- connect --------------------------------------------------------------------------
    def _connect(self, timeout_s: float) -> BaseInfo:
        if self._closed:
            raise HalError(f"base {self.cfg.where} is closed")
        if self._thread is not None:
            return self._info()
        dying = self._dying
        if dying is not None and dying.is_alive():
            dying.join(3.0)  # the I/O thread of a failed connect, still saying goodbye
            if dying.is_alive():
                raise HalError(f"the last connect to {self.cfg.where} is still shutting down")
        # A fresh start, also when an earlier connect() failed.
        self._connected_once.clear()
        self._connect_error = None
        self._stop_io.clear()
        self._connect_timeout_s = timeout_s
        # Registered before the thread starts: the atexit goodbye must also end a session
        # that a connect still running (or timed out) has opened.
        _live.add(self)
        self._thread = threading.Thread(
            target=self._io_loop, args=(time.monotonic() + timeout_s,),
            name=f"arcos-io {self.cfg.where}", daemon=True,
        )  # fmt: skip
        self._thread.start()
        # Every wait of the handshake and session set-up ends at the deadline; the margin
        # covers the last poll.
        self._connected_once.wait(timeout_s + 0.5)
        if self._connect_error is not None or not self._up or self._closed:
            err = self._connect_error or HalTimeoutError(
                f"connecting to the robot on {self.cfg.where} took longer than {timeout_s} s"
            )
            if self._closed:
                err = HalError(f"connect to {self.cfg.where} cancelled: the base was closed")
            # The I/O thread owns the port: it sends CLOSE (a session OPEN may have
            # started) and closes the port itself, so nothing is left open.
            self._stop_io.set()
            self._thread.join(1.0)
            self._dying, self._thread = self._thread, None
            raise err
        return self._info()

    def _info(self) -> BaseInfo:
        ident = self.identity or Identity("", "", "")
        fw = self.config.firmware_version if self.config else ""
        return BaseInfo(ident.name, ident.robot_class, ident.subclass, fw, self.baud)

    # --- the I/O thread -------------------------------------------------------------------
    def _io_loop(self, first_deadline: float) -> None:
        try:
            self._io_run(first_deadline)
        finally:
            if self._closed:
                # close() left the goodbye to this thread, the only user of the port.
                self._goodbye()

    def _io_run(self, first_deadline: float) -> None:
        first = True
        backoff = 0.2
        while not self._stop_io.is_set():
            if _shutdown.is_set():
                self._shutdown_from_io()
                return
            if not self._up:
                try:
                    self._establish(first_deadline if first else time.monotonic() + 5.0)
                    self._link_up()
                    backoff = 0.2
                    if first:
                        self._connected_once.set()
                    first = False
                except Exception as err:  # a top loop: every failure is reported, none kills it
                    # STOP, ENABLE 0 and CLOSE: a session that OPEN started must not stay
                    # open with the motors enabled after a connect that failed.
                    self._goodbye()
                    if first or not self.cfg.reconnect:
                        self._connect_error = self._connect_failure(err)
                        self._connected_once.set()
                        return
                    self._reconnect_failed(str(err))
                    self._stop_io.wait(backoff)
                    backoff = min(backoff * 2, 2.0)
                continue
            self._pump()

    def _pump(self) -> None:
        port = self._port
        try:
            assert port is not None
            data = port.read(256)
            for payload in self._pk.feed(data):
                self._dispatch(payload)
            now = time.monotonic()
            if now - self._last_tx >= self._pulse_s and not self.keepalive_paused:
                self._write(Cmd.PULSE)
            if now - self._last_sip_at > self.cfg.link_timeout_ms / 1000.0:
                raise HalError(f"no SIP from the robot for {self.cfg.link_timeout_ms} ms")
        except (serial.SerialException, OSError, HalError, AssertionError) as err:
            self._link_lost(str(err))

    def _dispatch(self, payload: bytes) -> None:
        kind = payload[0]
        if kind in SIP_TYPES:
            try:
                sip = parse_sip(payload)
            except ProtocolError as err:
                log.debug("arcos.bad_sip", error=str(err))
                return
            self._on_sip(sip)
        elif kind in (0xFF, 0xFE):
            raise HalError("the robot's controller reset (packet 0xFF)")
        # Other packet types (encoder, IO, gyro, simulator...) are skipped.

    def _on_sip(self, sip: Sip) -> None:
        odo = self._odo
        if odo is None:
            return
        odo.update(sip.x_raw, sip.y_raw, sip.th_raw)
        fw_heading = odo.raw_heading_deg
        f = odo.factors
        trans = (sip.left_vel + sip.right_vel) / 2.0 * f.vel_mm_s
        if sip.rot_vel_ddeg_s is not None:
            rot = sip.rot_vel_ddeg_s / 10.0
        else:
            rot = math.degrees((sip.right_vel - sip.left_vel) / 2.0 * f.vel_mm_s * f.diff_rad_s)
        now = time.monotonic()
        st = BaseStatus(
            pose=Pose(odo.x_mm, odo.y_mm, odo.heading_deg), trans_vel_mm_s=trans,
            rot_vel_deg_s=rot, battery_v=sip.battery_v, left_stall=sip.left_stall,
            right_stall=sip.right_stall, bumpers_front=sip.bumpers_front,
            bumpers_rear=sip.bumpers_rear, motors_enabled=sip.motors_enabled,
            estop=sip.estop, stamp_s=now,
        )  # fmt: skip
        with self._cond:
            self._last_sip = sip
            self._snapshot = st
            self._heading_unwrapped = odo.heading_unwrapped_deg
            self._fw_heading_deg = fw_heading
            self._sip_seq += 1
            self._last_sip_at = now
            self._cond.notify_all()

    def _write(self, cmd: int, arg: int | None = None) -> None:
        port = self._port
        if port is None:
            raise HalError(f"not connected to the robot on {self.cfg.where}")
        data = frame(encode_command(cmd, arg))
        with self._wlock:
            try:
                port.write(data)
            except (serial.SerialException, OSError, TypeError, ValueError) as err:
                # pyserial raises TypeError/ValueError for a port closed under the call.
                raise HalError(f"write to the robot on {self.cfg.where} failed: {err}") from err
            self._last_tx = time.monotonic()

    def _close_port(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(Exception):
                port.close()
        self._pk.reset()

    def _shutdown_from_io(self) -> None:
        log.warning("arcos.shutdown_signal", port=self.cfg.where)
        self._closed = True
        self._goodbye()
        with self._cond:
            self._up = False
            self._cond.notify_all()
        self._connect_error = HalError(
            f"connect to {self.cfg.where} cancelled by a shutdown signal"
        )
        self._connected_once.set()

    def _goodbye(self) -> None:
        # ARIA: ENABLE 0, 100 ms, CLOSE; p2os: STOP, CLOSE. We do all three, whenever a
        # port is open: also with the link "down", since the robot may still hear us.
        if self._port is None and self._opens_sent and not self.cfg.tcp:
            # A reconnect closed the serial port (to reopen it) when close() came: the
            # robot's session, OPENed before, may still be open with its motors enabled.
            with contextlib.suppress(Exception):
                self._port = self._open_port(self.baud or self._candidate_bauds()[0])
        if self._port is not None:
            with contextlib.suppress(Exception):
                self._write(Cmd.STOP)
                self._write(Cmd.ENABLE, 0)
                time.sleep(0.1)
                self._write(Cmd.CLOSE)
                self._opens_sent = 0  # no session left to end
                self._port.flush()
                if self._port is not None:
                    drain(self._port, Packetizer(), quiet_s=0.05, max_s=0.2)
        self._close_port()

    # --- the contract -----------------------------------------------------------------------
    def _status(self) -> BaseStatus:
        with self._cond:
            st = self._snapshot
        if st is None:
            raise HalError(f"no status yet from the robot on {self.cfg.where}: connect() first")
        return st

    def link_down(self) -> str | None:
        if self._closed:
            why = " (shut down by signal)" if _shutdown.is_set() else ""
            return f"base {self.cfg.where} is closed{why}"
        if not self._up:
            what = "reconnecting" if self.cfg.reconnect else "reconnect=0, so it stays down"
            # Why, since an unplugged cable and a robot switched off read alike otherwise:
            # the last reconnect try's error ("no serial port ..." or "no reply to SYNC0
            # ...: is the robot on?"), or before the first, what ended the link.
            why = f": {self._down_why}" if self._down_why else ""
            return f"link to the robot on {self.cfg.where} is down ({what}){why}"
        return None

    def link_losses(self) -> int:
        return self.reconnects

    def link_recovers(self) -> bool:
        return bool(self.cfg.reconnect) and not self._closed

    def _require_up(self) -> None:
        why = self.link_down()
        if why is not None:
            raise HalError(why)

    def _next_sip(self, seq: int, timeout_s: float) -> int:
        """Wait for a SIP newer than `seq`; returns the new sequence number (or `seq`)."""
        with self._cond:
            self._cond.wait_for(
                lambda: self._sip_seq > seq or not self._up or self._closed,
                timeout=max(0.0, timeout_s),
            )
            return self._sip_seq

    def _heading(self) -> tuple[float, BaseStatus, float]:
        """(unwrapped heading, newest status, heading as the firmware counts it)."""
        with self._cond:
            if self._snapshot is None:
                raise HalError(f"no status yet from the robot on {self.cfg.where}: no SIP")
            return self._heading_unwrapped, self._snapshot, self._fw_heading_deg

    def _check_safe(self, st: BaseStatus) -> None:
        fault = st.safety_fault
        if fault is not None:
            raise SafetyStopError(f"{fault} on the robot at {self.cfg.where}; motion stopped")

    def _quiet_stop(self) -> None:
        with contextlib.suppress(Exception):
            self._write(Cmd.STOP)

    def _stop(self, timeout_s: float) -> None:
        if not self._closed:
            # Sent even while the link is down: on a serial line the robot may still hear it.
            self._quiet_stop()
        self._require_up()
        deadline = time.monotonic() + timeout_s
        seq = self._sip_seq
        while True:
            seq = self._next_sip(seq, deadline - time.monotonic())
            if not self._status_or_raise().moving:
                return
            if time.monotonic() >= deadline:
                raise HalTimeoutError(
                    f"robot on {self.cfg.where} still moving {timeout_s} s after STOP"
                )

    def _status_or_raise(self) -> BaseStatus:
        self._require_up()
        return self._status()

    def _emergency_stop(self) -> None:
        self._estops += 1
        # STOP first: E_STOP is P2OS 1.8+ (ARCOS.md §3) and older firmware ignores it;
        # on newer firmware the E_STOP right behind it overrides the deceleration.
        self._quiet_stop()
        with contextlib.suppress(Exception):
            self._write(Cmd.E_STOP)

    def _close(self) -> None:
        _live.discard(self)
        self._stop_io.set()
        with self._cond:
            self._cond.notify_all()  # a waiting rotate_by gives up now
        threads = [t for t in (self._thread, self._dying) if t is not None]
        me = threading.current_thread()
        for t in threads:
            if t is not me:
                t.join(3.0)
        # A live I/O thread says goodbye itself when it ends (it owns the port); only a
        # port no thread uses any more is closed from here.
        if not any(t.is_alive() for t in threads):
            self._goodbye()
        self._up = False
