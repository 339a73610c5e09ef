"""Fixtures: the ARCOS emulator on a pty and on TCP, and the base backends under test.

Fast settings (300 deg/s, 2000 deg/s^2, SIPs every 50 ms) keep a 36-step sweep to a few
seconds; tests about the real values (2 s watchdog, 100 ms SIPs) set them explicitly.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest

from hal.arcos_emulator import ArcosEmulator, EmulatorOptions
from hal.base import Base, open_base
from hal.kinematics import MotionLimits


def fast_options(**kw: object) -> EmulatorOptions:
    base: dict[str, object] = {
        "limits": MotionLimits(rot_vel_max_deg_s=300, rot_accel_deg_s2=2000, rot_decel_deg_s2=2000),
        "sip_ms": 50,
    }
    base.update(kw)
    return EmulatorOptions(**base)  # type: ignore[arg-type]


@pytest.fixture
def make_emulator() -> Iterator[Callable[..., ArcosEmulator]]:
    """make(**options) -> a fast ArcosEmulator; make(cls=Subclass, ...) for one that acts
    out a firmware or link condition. Each is stopped after the test."""
    made: list[ArcosEmulator] = []

    def make(cls: type[ArcosEmulator] = ArcosEmulator, **kw: object) -> ArcosEmulator:
        emu = cls(fast_options(**kw))
        made.append(emu)
        return emu

    yield make
    for emu in made:
        emu.stop()


@pytest.fixture
def make_base() -> Iterator[Callable[[str], Base]]:
    made: list[Base] = []

    def make(url: str) -> Base:
        b = open_base(url)
        made.append(b)
        return b

    yield make
    for b in made:
        b.close()


@dataclass
class Rig:
    """A connected base under contract test plus a way to press its e-stop."""

    base: Base
    press_estop: Callable[[], None]
    kind: str


@pytest.fixture(params=["sim", "arcos-pty", "arcos-tcp"])
def rig(request: pytest.FixtureRequest, make_emulator, make_base) -> Rig:  # type: ignore[no-untyped-def]
    kind = request.param
    if kind == "sim":
        base = make_base("sim://?speed=4&rot_vel=100&rot_accel=300&seed=3")
        base.connect(timeout_s=5)
        return Rig(base, lambda: base.inject_fault("estop"), kind)  # type: ignore[attr-defined]
    emu = make_emulator()
    if kind == "arcos-pty":
        url = f"arcos://{emu.start_pty()}?baud=9600"
    else:
        host, port = emu.start_tcp()
        url = f"arcos+tcp://{host}:{port}"
    base = make_base(url)
    base.connect(timeout_s=10)
    return Rig(base, emu.press_estop, kind)
