"""The mobile-base contract, and `open_base(url)` which picks a backend by URL scheme.

Backends (imported lazily, so `sim://` needs no pyserial and `arcos://` no world files):
- ``arcos:///dev/ttyS0?baud=auto``  ARCOS/P2OS over a serial port (hal.base.arcos)
- ``arcos+tcp://127.0.0.1:8101``     ARCOS over TCP, as MobileSim/AMRISim and our emulator serve it
- ``sim://?world=demo&place=P&x=0&y=0&heading=37&seed=1``  the simulated base (hal.base.sim)

Public methods check arguments and timeouts; backends implement the protected ``_hooks``.
Headings are degrees, counter-clockwise positive, as ARCOS odometry.
"""

from __future__ import annotations

import importlib
import math
import threading
import time
from abc import abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from urllib.parse import urlsplit

from hal.device import Device, load_backend

#: The finest rotate_by tolerance: DHEAD and HEAD take whole degrees (ARCOS.md §3), so
#: the firmware can land up to half a degree from a target.
MIN_TOLERANCE_DEG = 0.5

_BACKENDS = {
    "arcos": "hal.base.arcos:ArcosBase",
    "arcos+tcp": "hal.base.arcos:ArcosBase",
    "sim": "hal.base.sim:SimBase",
}


@dataclass(frozen=True)
class Pose:
    """Odometry pose: millimetres and degrees (CCW positive, wrapped to [-180, 180))."""

    x_mm: float
    y_mm: float
    heading_deg: float


@dataclass(frozen=True)
class BaseStatus:
    """One snapshot of the base, as of `stamp_s` (time.monotonic())."""

    pose: Pose
    trans_vel_mm_s: float
    rot_vel_deg_s: float
    battery_v: float
    left_stall: bool
    right_stall: bool
    bumpers_front: int
    bumpers_rear: int
    motors_enabled: bool
    estop: bool
    stamp_s: float

    @property
    def moving(self) -> bool:
        return abs(self.trans_vel_mm_s) > 1.0 or abs(self.rot_vel_deg_s) > 0.5

    @property
    def safety_fault(self) -> str | None:
        """A reason the base must not move (e-stop, stall, bumper), or None."""
        if self.estop:
            return "e-stop pressed"
        if self.left_stall or self.right_stall:
            return "wheel stall"
        if self.bumpers_front or self.bumpers_rear:
            return "bumper pressed"
        return None


@dataclass(frozen=True)
class BaseInfo:
    """What the base said about itself at connect."""

    name: str
    robot_class: str
    subclass: str
    firmware: str = ""
    baud: int | None = None


class Base(Device):
    """A differential-drive base that can turn on the spot. A context manager."""

    def __init__(self, url: str) -> None:
        super().__init__(url)
        # Bumped by stop() and emergency_stop(), so a rotate_by running in another thread
        # gives up at once instead of finishing (or re-trying) its turn.
        self._interrupts = 0
        # Held while the counter is bumped, and by a backend while it checks the counter
        # and sends a motion command: so a stop() can never slip in between a turn's
        # check and its command and then be overtaken by that command on the wire.
        self._motion_lock = threading.RLock()

    # --- public API -----------------------------------------------------------------
    def connect(self, timeout_s: float = 10.0) -> BaseInfo:
        """Connect, stop any motion left over, enable motors. Raises HalTimeoutError."""
        _check_timeout(timeout_s)
        return self._connect(timeout_s)

    def status(self) -> BaseStatus:
        """The latest status (non-blocking: the newest snapshot the backend has)."""
        return self._status()

    def link_down(self) -> str | None:
        """Why the backend knows its link to the robot is down now (lost and reconnecting,
        closed), or None: `status()` then still gives the last snapshot, which is old."""
        return None

    def link_losses(self) -> int:
        """How often the link has gone down since connect (the backend reconnecting each
        time): a change says the odometry may have started again, as a new session's can."""
        return 0

    def link_recovers(self) -> bool:
        """Whether a link that goes down comes back by itself (the backend reconnects), so a
        job may wait for it rather than fail."""
        return False

    def rotate_by(
        self, angle_deg: float, timeout_s: float = 30.0, tolerance_deg: float = 1.5
    ) -> BaseStatus:
        """Turn on the spot by `angle_deg` (CCW positive) and return once the turn is
        within `tolerance_deg` and the wheels have stopped.

        `tolerance_deg` must be at least MIN_TOLERANCE_DEG: the firmware takes headings in
        whole degrees, so nothing finer can be promised.

        Raises ValueError for an angle beyond +-360 or a tolerance below the floor,
        HalTimeoutError when not done within `timeout_s` (the base is stopped),
        SafetyStopError on e-stop, stall or bumper, or when stop()/emergency_stop() is
        called meanwhile from another thread (the base is stopped), and HalError when the
        motors are disabled or the link is down.
        """
        _check_timeout(timeout_s)
        if not -360.0 <= angle_deg <= 360.0:
            raise ValueError(f"angle_deg must be within [-360, 360], got {angle_deg}")
        if not (math.isfinite(tolerance_deg) and tolerance_deg >= MIN_TOLERANCE_DEG):
            raise ValueError(
                f"tolerance_deg must be a number >= {MIN_TOLERANCE_DEG} (DHEAD/HEAD take "
                f"whole degrees), got {tolerance_deg}"
            )
        return self._rotate_by(angle_deg, timeout_s, tolerance_deg)

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop with the normal deceleration; motors stay enabled."""
        _check_timeout(timeout_s)
        with self._motion_lock:
            self._interrupts += 1
        self._stop(timeout_s)

    def emergency_stop(self) -> None:
        """Stop at once, overriding deceleration. Never raises for a closed link.
        A rotate_by running in another thread raises SafetyStopError."""
        with self._motion_lock:
            self._interrupts += 1
        self._emergency_stop()

    def _interrupted_since(self, mark: int) -> bool:
        """True when stop() or emergency_stop() was called after `mark` was read
        from `self._interrupts` (backends poll this while turning)."""
        return self._interrupts != mark

    def close(self) -> None:
        """Stop, disable motors, end the session. Safe to call twice."""
        super().close()

    # --- backend hooks --------------------------------------------------------------
    @abstractmethod
    def _connect(self, timeout_s: float) -> BaseInfo: ...

    @abstractmethod
    def _status(self) -> BaseStatus: ...

    @abstractmethod
    def _rotate_by(
        self, angle_deg: float, timeout_s: float, tolerance_deg: float
    ) -> BaseStatus: ...

    @abstractmethod
    def _stop(self, timeout_s: float) -> None: ...

    @abstractmethod
    def _emergency_stop(self) -> None: ...


def _check_timeout(timeout_s: float) -> None:
    if not timeout_s > 0:
        raise ValueError(f"timeout_s must be > 0, got {timeout_s}")


def wait_until(predicate: Callable[[], object], timeout_s: float, interval_s: float = 0.01) -> bool:
    """Poll `predicate` until true or `timeout_s` passes; returns its last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval_s)


_EXAMPLES = "arcos:///dev/ttyS0?baud=auto, arcos+tcp://HOST:8101, sim://?world=demo"
# What each backend parses its URL with (pure: no device, no backend made).
_PARSERS = {
    "arcos": "hal.arcos.url:parse_arcos_url",
    "arcos+tcp": "hal.arcos.url:parse_arcos_url",
    "sim": "hal.base.sim:parse_sim_url",
}


def open_base(url: str) -> Base:
    """Make (not connect) the base backend named by `url`'s scheme."""
    return load_backend("base", url, _BACKENDS, _EXAMPLES)  # type: ignore[return-value]


def check_base_url(url: str) -> None:
    """Parse `url` as its backend would, touching no device and making no backend (a sim
    base made and closed would unregister the live one of its name). Raises UrlError
    saying what is wrong, as open_base would."""
    target = _PARSERS.get(urlsplit(url).scheme)
    if target is None:
        open_base(url)  # an unknown scheme: its UrlError lists the known ones
        return
    module, fn = target.split(":")
    getattr(importlib.import_module(module), fn)(url)
