"""Why the base is down or still, said where it is read (link_down(), `robotctl status`):
an adapter unplugged and a robot switched off read differently, a reconnect that keeps
failing logs once a minute rather than every try, a turn cut off by an unplug says the
robot may go on turning, and motors off show on the status line."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import structlog

from hal.base import Base, wait_until
from hal.kinematics import MotionLimits
from robotd.errors import HalError
from robotd.status_view import base_line
from tests.hal.conftest import fast_options
from tests.hal.usb_rig import UsbLink, UsbRobot

#: A 170 deg turn takes about 3 s: an unplug 0.5 s in cuts it off.
SLOW = MotionLimits(rot_vel_max_deg_s=60, rot_accel_deg_s2=300, rot_decel_deg_s2=300)


@pytest.fixture
def usb(tmp_path: Path) -> Iterator[tuple[UsbRobot, UsbLink]]:
    """A robot on an adapter plugged in as tmp_path/ttyUSB0."""
    emu = UsbRobot(fast_options(limits=SLOW))
    link = emu.start_usb(tmp_path)
    yield emu, link
    emu.stop()


def _up(make_base: Any, link: UsbLink) -> Base:
    base: Base = make_base(f"arcos://{link.path}?baud=9600&link_timeout_ms=400")
    base.connect(timeout_s=5)
    return base


def _status(base: Base, link: UsbLink) -> dict[str, Any]:
    """The base part of robotd's status reply for this base, in robotd.commands' keys
    (built here: that module's Daemon is not what these tests are about)."""
    st, why = base.status(), base.link_down()
    return {
        "url": f"arcos://{link.path}", "link": "up" if why is None else "down",
        **({"error": why} if why else {}),
        "status_age_s": round(time.monotonic() - st.stamp_s, 1),
        "heading_deg": st.pose.heading_deg, "battery_v": st.battery_v, "moving": st.moving,
        "motors_enabled": st.motors_enabled, "safety_fault": st.safety_fault,
    }  # fmt: skip


def _down_after_a_try(base: Base) -> str:
    """link_down() once a reconnect try has failed (it no longer says only "lost: ...")."""
    assert wait_until(lambda: ": lost: " not in (base.link_down() or ": lost: "), 10.0), (
        base.link_down()
    )
    return base.link_down() or ""


def test_unplugged_says_the_port_is_gone(usb, make_base) -> None:  # type: ignore[no-untyped-def]
    """An adapter unplugged: link_down() names the port that is no longer there."""
    _, link = usb
    base = _up(make_base, link)
    link.unplug()
    assert f"is down (reconnecting): no serial port {link.path} (" in _down_after_a_try(base)


def test_robot_off_says_no_reply_is_the_robot_on(usb, make_base) -> None:  # type: ignore[no-untyped-def]
    """The robot switched off (the adapter still there): link_down() says no reply to
    SYNC0 and asks whether the robot is on."""
    emu, link = usb
    base = _up(make_base, link)
    emu.power(False)
    down = _down_after_a_try(base)
    assert (True, True) == (
        f"is down (reconnecting): no reply to SYNC0 at 9600 baud on {link.path}" in down,
        "is the robot on?" in down,
    ), down


def test_before_a_try_fails_it_says_what_ended_the_link(usb, make_base) -> None:  # type: ignore[no-untyped-def]
    """Between the loss and the first failed try, link_down() says what ended the link."""
    emu, link = usb
    base = _up(make_base, link)
    emu.power(False)
    assert wait_until(lambda: base.link_down() is not None, 3.0)
    assert f"link to the robot on {link.path} is down (reconnecting): lost: no SIP" in (
        base.link_down() or ""
    ), base.link_down()


def test_status_says_why_the_link_is_down(usb, make_base) -> None:  # type: ignore[no-untyped-def]
    """`robotctl status`'s base line carries the reason (here: robot off)."""
    emu, link = usb
    base = _up(make_base, link)
    emu.power(False)
    _down_after_a_try(base)
    line = base_line(_status(base, link))
    assert f"LINK DOWN (link to the robot on {link.path} is down (reconnecting): no reply" in (
        line
    ), line


def test_the_link_back_up_says_nothing_of_the_old_reason(usb, make_base) -> None:  # type: ignore[no-untyped-def]
    """Plugged in again, the link is up and link_down() is None: no stale reason."""
    _, link = usb
    base = _up(make_base, link)
    link.unplug()
    _down_after_a_try(base)
    link.plug("ttyUSB0")
    assert wait_until(lambda: base.link_down() is None, 5.0), base.link_down()


def _failures(logs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [e for e in logs if e["event"] == "arcos.reconnect_failed"]


def test_a_reconnect_failing_alike_logs_once_then_once_a_change(usb, make_base) -> None:  # type: ignore[no-untyped-def]
    """Unplugged for 4 s (5 tries or more): one reconnect_failed line; plugged in with the
    robot off, the new error is logged at once: two lines in all."""
    emu, link = usb
    base = _up(make_base, link)
    with structlog.testing.capture_logs() as logs:
        link.unplug()
        time.sleep(4.0)
        unplugged = len(_failures(logs))
        emu.power(False)
        link.plug("ttyUSB0")
        assert wait_until(lambda: len(_failures(logs)) >= 2, 10.0), _failures(logs)
    first, second = _failures(logs)[:2]
    assert (1, True, True) == (
        unplugged,
        first["error"].startswith("no serial port"),
        second["error"].startswith("no reply to SYNC0"),
    ), _failures(logs)
    assert base.link_down()


def test_a_reconnect_failing_alike_is_logged_again_with_a_count(usb, make_base) -> None:  # type: ignore[no-untyped-def]
    """With the interval at 1 s, an unplug of 5 s logs again with the tries since the last
    line (repeats) and how long it has failed so (since_s)."""
    _, link = usb
    base = _up(make_base, link)
    base.reconnect_log_every_s = 1.0  # type: ignore[attr-defined]
    with structlog.testing.capture_logs() as logs:
        link.unplug()
        time.sleep(5.0)
    lines = _failures(logs)
    later = lines[1:]
    assert (True, False, True) == (
        1 <= len(later) < 5,
        "repeats" in lines[0],
        all(e["repeats"] >= 1 and e["since_s"] >= 1 for e in later),
    ), lines


def test_a_turn_cut_off_by_an_unplug_says_the_robot_may_go_on(usb, make_base) -> None:  # type: ignore[no-untyped-def]
    """A 170 deg turn whose adapter is pulled 0.5 s in fails saying the link is down, the
    STOP may not have arrived, and the robot may turn on until its watchdog stops it."""
    _, link = usb
    base = _up(make_base, link)
    errors: list[BaseException] = []

    def turn() -> None:
        try:
            base.rotate_by(170, timeout_s=10)
        except HalError as err:
            errors.append(err)

    t = threading.Thread(target=turn)
    t.start()
    time.sleep(0.5)
    link.unplug()
    t.join(5.0)
    msg = str(errors[0]) if errors else "no error"
    assert (True, True) == (
        f"link to the robot on {link.path} is down (reconnecting)" in msg,
        msg.endswith(
            "deg in, and the STOP sent may not have reached the robot: the robot may go on "
            "turning until its watchdog (about 2 s) stops it"
        ),
    ), msg


def test_status_line_says_motors_off(usb, make_base) -> None:  # type: ignore[no-untyped-def]
    """Motor power off: the status line says `motors OFF`, not just `still, fault: none`."""
    emu, link = usb
    emu.motors(False)
    base = _up(make_base, link)
    line = base_line(_status(base, link))
    assert "still, motors OFF, fault: none" in line, line


def test_status_line_with_motors_on_says_nothing_of_them(usb, make_base) -> None:  # type: ignore[no-untyped-def]
    """Motors on: the status line is as before."""
    _, link = usb
    base = _up(make_base, link)
    line = base_line(_status(base, link))
    assert line.endswith("still, fault: none"), line
