"""The base contract, run over every backend: sim, ARCOS over a pty, ARCOS over TCP."""

from __future__ import annotations

import threading
import time

import pytest

from robotd.errors import HalError, HalTimeoutError, SafetyStopError

from .conftest import Rig


def _turned(rig: Rig, steps: list[float]) -> float:
    """Total odometric turn over a sequence of rotate_by calls (wrap-safe)."""
    total = 0.0
    last = rig.base.status().pose.heading_deg
    for step in steps:
        h = rig.base.rotate_by(step, timeout_s=10).pose.heading_deg
        total += (h - last + 180.0) % 360.0 - 180.0
        last = h
    return total


def test_connect_reports_subclass(rig: Rig) -> None:
    """connect() reports the robot's subclass (p2dx)."""
    assert "p2dx" == rig.base.connect().subclass


def test_motors_enabled_after_connect(rig: Rig) -> None:
    """After connect the motors are enabled (the firmware starts with them off)."""
    assert True is rig.base.status().motors_enabled


def test_at_rest_after_connect(rig: Rig) -> None:
    """After connect the base is not moving and reports a battery voltage."""
    st = rig.base.status()
    assert (False, 13.0) == (st.moving, st.battery_v)


def test_rotate_10_within_tolerance(rig: Rig) -> None:
    """rotate_by(10) turns 10 deg within the tolerance."""
    assert abs(_turned(rig, [10.0]) - 10.0) <= 1.5


def test_rotate_returns_stopped(rig: Rig) -> None:
    """rotate_by returns only once the wheels have stopped."""
    assert False is rig.base.rotate_by(-30, timeout_s=10).moving


def test_rotate_negative_45(rig: Rig) -> None:
    """rotate_by(-45) turns clockwise by 45 deg."""
    assert abs(_turned(rig, [-45.0]) + 45.0) <= 1.5


def test_rotate_more_than_half_turn(rig: Rig) -> None:
    """A 250 deg turn (more than one DHEAD may carry) goes the long way round."""
    total = [0.0]
    done = threading.Event()

    def watch() -> None:  # integrate the heading while it turns, wrap-safe
        last = rig.base.status().pose.heading_deg
        while not done.is_set():
            time.sleep(0.01)
            h = rig.base.status().pose.heading_deg
            total[0] += (h - last + 180.0) % 360.0 - 180.0
            last = h

    t = threading.Thread(target=watch)
    t.start()
    try:
        rig.base.rotate_by(250, timeout_s=10)
        time.sleep(0.1)
    finally:
        done.set()
        t.join(2)
    assert abs(total[0] - 250.0) <= 1.5


def test_36_steps_make_a_full_turn(rig: Rig) -> None:
    """36 turns of 10 deg end within 2 deg of a full turn."""
    assert abs(_turned(rig, [10.0] * 36) - 360.0) <= 2.0


def test_timeout_raises_and_stops(rig: Rig) -> None:
    """A turn that cannot finish in time raises HalTimeoutError and the base is stopped."""
    with pytest.raises(HalTimeoutError):
        rig.base.rotate_by(180, timeout_s=0.15)
    rig.base.stop(timeout_s=3)
    assert False is rig.base.status().moving


def test_estop_raises_safety_stop(rig: Rig) -> None:
    """A pressed e-stop makes rotate_by raise SafetyStopError."""
    rig.press_estop()
    time.sleep(0.2)
    with pytest.raises(SafetyStopError):
        rig.base.rotate_by(10, timeout_s=5)


def test_emergency_stop_interrupts_turn(rig: Rig) -> None:
    """emergency_stop() from another thread ends a running turn with SafetyStopError."""
    errors: list[BaseException] = []

    def turn() -> None:
        try:
            rig.base.rotate_by(300, timeout_s=10)
        except BaseException as err:
            errors.append(err)

    t = threading.Thread(target=turn)
    t.start()
    time.sleep(0.3)
    rig.base.emergency_stop()
    t.join(5)
    assert [SafetyStopError] == [type(e) for e in errors]


def test_stop_at_rest_returns(rig: Rig) -> None:
    """stop() on a base at rest returns and leaves the motors enabled."""
    rig.base.stop(timeout_s=2)
    assert True is rig.base.status().motors_enabled


def test_close_twice_is_safe(rig: Rig) -> None:
    """close() can be called twice."""
    rig.base.close()
    rig.base.close()
    assert rig.base._closed


def test_rotate_after_close_raises(rig: Rig) -> None:
    """Motion after close() raises HalError."""
    rig.base.close()
    with pytest.raises(HalError):
        rig.base.rotate_by(10)


def test_angle_out_of_range_raises(rig: Rig) -> None:
    """rotate_by beyond +-360 deg is a ValueError."""
    with pytest.raises(ValueError, match="angle_deg"):
        rig.base.rotate_by(400)


def test_zero_timeout_raises(rig: Rig) -> None:
    """A non-positive timeout is a ValueError."""
    with pytest.raises(ValueError, match="timeout_s"):
        rig.base.rotate_by(10, timeout_s=0)


@pytest.mark.parametrize("tolerance", [0.1, -1.0, float("nan")])
def test_tolerance_below_floor_raises(rig: Rig, tolerance: float) -> None:
    """A tolerance finer than the firmware's whole degrees (or not a number) is a ValueError."""
    with pytest.raises(ValueError, match="tolerance_deg"):
        rig.base.rotate_by(5, tolerance_deg=tolerance)
