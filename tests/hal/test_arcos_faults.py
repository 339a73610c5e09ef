"""The ARCOS driver under firmware and link conditions a real Pioneer has: old P2OS that
ignores E_STOP, stop() racing a turn, a deaf RX line, latency, a lost OPEN, motors with no
power, line noise, and close() during connect. Each emulator subclass acts one out."""

from __future__ import annotations

import os
import threading
import time

import pytest

from hal.arcos import Cmd
from hal.arcos_emulator import ArcosEmulator
from hal.base import wait_until
from hal.kinematics import MotionLimits
from robotd.errors import HalError, HalTimeoutError

#: Slow enough that a 170 deg turn takes about 3 s: a robot still busy after 1 s was not
#: stopped, whatever the driver reported.
SLOW = MotionLimits(rot_vel_max_deg_s=60, rot_accel_deg_s2=300, rot_decel_deg_s2=300)


class OldP2OS(ArcosEmulator):
    """P2OS before 1.8: E_STOP (55) is unknown and ignored."""

    def _command(self, cmd: int, arg: int | str | None) -> None:
        if cmd != Cmd.E_STOP:
            super()._command(cmd, arg)


class DeafLink(ArcosEmulator):
    """The robot hears us, but once `mute` is set its SIPs never reach us (a failed RX
    line or adapter)."""

    mute = False

    def _flush_out(self, now: float) -> None:
        if self.mute:
            self._out.clear()
            return
        super()._flush_out(now)


class LoseOpen(ArcosEmulator):
    """The first `lose` OPENs are lost on the line."""

    lose = 1

    def _handle(self, payload: bytes, now: float) -> None:
        if self.session == "ready" and payload[:1] == bytes([Cmd.OPEN]) and self.lose > 0:
            self.lose -= 1
            return
        super()._handle(payload, now)


class NoMotorPower(ArcosEmulator):
    """Motor power is off: ENABLE has no effect."""

    def _command(self, cmd: int, arg: int | str | None) -> None:
        if cmd != Cmd.ENABLE:
            super()._command(cmd, arg)


class FalseHeader(ArcosEmulator):
    """Line noise FA FB C5 (a header claiming a 200-byte packet) before the next SIP
    once `burst` is set."""

    burst = False

    def _send(self, payload: bytes) -> None:
        if self.burst and payload[0] in (0x32, 0x33):
            self.burst = False
            self._out.append((time.monotonic(), b"\xfa\xfb\xc5"))
        super()._send(payload)


def _turn_in_thread(base, angle: float, timeout_s: float, errors: list) -> threading.Thread:  # type: ignore[no-untyped-def]
    def turn() -> None:
        try:
            base.rotate_by(angle, timeout_s=timeout_s)
        except Exception as err:
            errors.append(err)

    t = threading.Thread(target=turn, daemon=True)
    t.start()
    return t


def _after(emu: ArcosEmulator, t0: float) -> list[int]:
    return [c for t, c, _ in emu.command_log() if t >= t0 and c != Cmd.PULSE]


# --- 1. emergency_stop on firmware without E_STOP ---------------------------------------
def test_emergency_stop_stops_old_p2os(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """On a P2OS that ignores E_STOP, emergency_stop() still leaves the robot at rest."""
    emu = make_emulator(OldP2OS, limits=SLOW)
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    base.connect(timeout_s=10)
    errors: list[Exception] = []
    t = _turn_in_thread(base, 170, 10, errors)
    assert wait_until(lambda: emu.model.moving, 2.0)
    base.emergency_stop()
    t.join(3)
    assert True is wait_until(lambda: not emu.model.busy, 1.0)


def test_emergency_stop_sends_stop_then_estop(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """emergency_stop() sends STOP, then E_STOP (which newer firmware uses to brake harder)."""
    emu = make_emulator()
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    base.connect(timeout_s=10)
    t0 = time.monotonic()
    base.emergency_stop()
    assert wait_until(lambda: len(_after(emu, t0)) >= 2, 1.0)
    assert [Cmd.STOP, Cmd.E_STOP] == _after(emu, t0)[:2]


# --- 2. stop() racing the turn's DHEAD ----------------------------------------------------
@pytest.mark.parametrize("how", ["stop", "emergency_stop"])
def test_stop_during_dhead_write_is_not_overtaken(make_emulator, make_base, how: str) -> None:  # type: ignore[no-untyped-def]
    """A stop() landing while rotate_by writes its DHEAD leaves the robot stopped, not
    turning the whole angle after the stop."""
    emu = make_emulator()
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    base.connect(timeout_s=10)
    writing = threading.Event()
    real_write = base._write

    def slow_write(cmd: int, arg: int | None = None) -> None:
        if cmd == Cmd.DHEAD:  # widen the window a thread switch opens here
            writing.set()
            time.sleep(0.03)
        real_write(cmd, arg)

    base._write = slow_write
    errors: list[Exception] = []
    t = _turn_in_thread(base, 120, 5, errors)
    assert writing.wait(2.0)
    getattr(base, how)()
    t.join(3)
    assert wait_until(lambda: not emu.model.busy, 2.0)
    assert abs(emu.model.odo_heading_deg) < 10.0


# --- 3. SIPs lost while commands still reach the robot ------------------------------------
def test_turn_that_loses_the_link_stops_the_robot(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """When SIPs stop mid-turn (reconnect=0), rotate_by raises and the robot is stopped."""
    emu = make_emulator(DeafLink, limits=SLOW, watchdog_ms=10_000)
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600&reconnect=0&link_timeout_ms=300")
    base.connect(timeout_s=10)
    errors: list[Exception] = []
    t = _turn_in_thread(base, 170, 10, errors)
    assert wait_until(lambda: emu.model.moving, 2.0)
    emu.mute = True
    t.join(3)
    assert True is wait_until(lambda: not emu.model.busy, 1.0)


@pytest.mark.parametrize("reconnect", ["0", "1"])
def test_close_after_link_loss_ends_the_session(make_emulator, make_base, reconnect: str) -> None:  # type: ignore[no-untyped-def]
    """close() after SIPs stopped still disables the motors and CLOSEs the session."""
    emu = make_emulator(DeafLink, watchdog_ms=10_000)
    base = make_base(
        f"arcos://{emu.start_pty()}?baud=9600&reconnect={reconnect}&link_timeout_ms=300"
    )
    base.connect(timeout_s=10)
    emu.mute = True
    assert wait_until(lambda: not base._up, 2.0)
    base.close()
    assert wait_until(lambda: emu.session == "wait", 1.0)
    assert ("wait", False) == (emu.session, emu.motors_enabled)


# --- 4. latency longer than the re-send patience ------------------------------------------
def test_slow_link_does_not_double_the_turn(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """With 250 ms latency each way, rotate_by(45) turns the robot 45 deg, never more: a
    correction sent while the first command is in flight does not add to it."""
    emu = make_emulator(latency_ms=250)
    host, port = emu.start_tcp()
    base = make_base(f"arcos+tcp://{host}:{port}?link_timeout_ms=3000&sync_timeout_ms=1500")
    base.connect(timeout_s=10)
    peak = [0.0]
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            peak[0] = max(peak[0], emu.model.odo_heading_deg)
            time.sleep(0.005)

    w = threading.Thread(target=watch)
    w.start()
    try:
        base.rotate_by(45, timeout_s=5)
    finally:
        done.set()
        w.join(2)
    assert peak[0] <= 45.0 + 1.5


# --- 5. a lost OPEN -------------------------------------------------------------------------
def test_lost_open_is_sent_again(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """When the first OPEN is lost, the driver sends it again and connects with SIPs."""
    emu = make_emulator(LoseOpen)
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    base.connect(timeout_s=10)
    assert ("open", True) == (emu.session, base.status().motors_enabled)


def test_no_sip_after_open_fails_connect(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """When no OPEN ever gets through, connect() raises HalTimeoutError saying so."""
    emu = make_emulator(LoseOpen)
    emu.lose = 1000  # type: ignore[attr-defined]
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    with pytest.raises(HalTimeoutError, match="no SIP after OPEN"):
        base.connect(timeout_s=5)


# --- 6. connect(timeout_s) -------------------------------------------------------------------
def test_connect_timeout_is_honoured(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """connect(timeout_s=0.5) to a slow-to-connect robot (no CONFIG) raises HalTimeoutError
    within about the timeout, not seconds later."""
    emu = make_emulator(config=False)
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    t0 = time.monotonic()
    with pytest.raises(HalTimeoutError):
        base.connect(timeout_s=0.5)
    assert time.monotonic() - t0 < 1.5


def test_timed_out_connect_leaves_no_session_open(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """After a connect() that timed out, the robot's session is CLOSEd and the port freed."""
    emu = make_emulator(config=False)
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    with pytest.raises(HalTimeoutError):
        base.connect(timeout_s=0.5)
    assert wait_until(lambda: emu.session == "wait", 1.0)
    assert ("wait", None) == (emu.session, base._port)


def test_silent_port_times_out_as_hal_error(make_base) -> None:  # type: ignore[no-untyped-def]
    """A port nothing answers on, with the timeout ending the baud scan, raises
    HalTimeoutError (not ProtocolError) naming the port and the rates tried."""
    master, slave = os.openpty()
    path = os.ttyname(slave)
    try:
        base = make_base(f"arcos://{path}")
        with pytest.raises(HalTimeoutError, match=f"9600, 19200 baud on {path}"):
            base.connect(timeout_s=1.2)
    finally:
        os.close(master)
        os.close(slave)


# --- 7. motors with no power ----------------------------------------------------------------
def test_motors_that_stay_off_fail_the_turn_at_once(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """When ENABLE has no effect, rotate_by raises HalError saying the motors are disabled
    instead of turning blind until its timeout."""
    emu = make_emulator(NoMotorPower)
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600")
    base.connect(timeout_s=10)
    with pytest.raises(HalError) as info:
        base.rotate_by(10, timeout_s=5)
    assert (HalError, True) == (type(info.value), "motors" in str(info.value))


# --- 9. a noise burst that looks like a long header ----------------------------------------------
def test_false_header_does_not_force_a_reconnect(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """Noise FA FB C5 on the line costs no reconnect with link_timeout_ms=400."""
    emu = make_emulator(FalseHeader, sip_ms=100)
    base = make_base(f"arcos://{emu.start_pty()}?baud=9600&link_timeout_ms=400")
    base.connect(timeout_s=10)
    seq = base._sip_seq
    emu.burst = True  # type: ignore[attr-defined]
    assert wait_until(lambda: base._sip_seq >= seq + 10, 3.0)
    assert (0, 1) == (base.reconnects, emu.sessions_opened)


# --- 10. close() during connect ---------------------------------------------------------------
def test_close_during_connect_cancels_it_with_hal_error(make_emulator, make_base) -> None:  # type: ignore[no-untyped-def]
    """close() from another thread while connect() scans rates makes connect() raise
    HalError (not a pyserial TypeError), and leaves no session open."""
    emu = make_emulator(baud=115200)  # baud=auto finds it last
    base = make_base(f"arcos://{emu.start_pty()}?baud=auto")
    errors: list[Exception] = []

    def connect() -> None:
        try:
            base.connect(timeout_s=15)
        except Exception as err:
            errors.append(err)

    t = threading.Thread(target=connect, daemon=True)
    t.start()
    time.sleep(0.5)
    base.close()
    t.join(5)
    assert ([HalError], "wait") == ([type(e) for e in errors], emu.session)
