"""The exposure lock of a V4L2 camera (``exposure=lock``): auto exposure and white balance
run until the picture's brightness settles, then exposure, gain and white balance are read
and set manually, held until the next `begin_sweep()` (or close); and the settings' check:
each set read back, what the driver did not take logged once and listed by `notes()`.

Mixed into hal.camera.v4l2.V4l2Camera, whose grabber thread alone touches the capture
(`_on_grabber`). A camera that refuses the manual exposure, reports none, or whose picture
the lock changes by more than LOCK_SHIFT_MAX_EV stops (one that reports an exposure it does
not use) is put back on auto exposure with a warning, the first time for each reason.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TypeVar

import cv2
import structlog

from hal.camera import Frame
from hal.camera.v4l2_controls import (
    LOCK_SETTLE_MAX_S,
    LOCK_SHIFT_MAX_EV,
    Applied,
    LightOptions,
    Setting,
    apply_settings,
    lock_plan,
    mean_grey,
    opencv_quiet,
    read_controls,
    release_plan,
    settled,
    shift_ev,
)
from robotd.errors import HalError

log = structlog.get_logger("hal.camera.v4l2")

_T = TypeVar("_T")


@dataclass(frozen=True)
class LockState:
    """The last exposure lock: held (`values` as read back) or fallen back to auto
    (`reason`), after `settle_s` of auto exposure at a mean grey level of `grey`."""

    locked: bool
    values: dict[str, float] = field(default_factory=dict)
    settle_s: float = 0.0
    grey: float = 0.0
    shift_ev: float = 0.0
    reason: str = ""

    def describe(self) -> str:
        """One line for `hal check`."""
        if not self.locked:
            return f"exposure lock fell back to auto exposure: {self.reason}"
        held = ", ".join(f"{k} {v:g}" for k, v in self.values.items())
        return (
            f"exposure locked after {self.settle_s:.1f} s of auto exposure: {held} "
            f"(mean grey {self.grey:.0f}, {self.shift_ev:+.2f} stops on locking)"
        )


class ExposureLock:
    """The lock and the settings' check; V4l2Camera sets these attributes."""

    path: str
    light: LightOptions
    _period_s: float
    _thread: threading.Thread | None
    _held: list[Setting]  # what a lock set, set again on a reopen
    _refused: dict[str, str]  # property -> what was wanted and read, logged once
    _warned: set[str]
    lock_state: LockState | None

    def _grab(self, timeout_s: float, not_before_s: float | None) -> Frame:
        raise NotImplementedError

    def _on_grabber(self, fn: Callable[[cv2.VideoCapture], _T], timeout_s: float) -> _T:
        raise NotImplementedError

    def _apply(self, cap: cv2.VideoCapture, plan: Sequence[Setting]) -> list[Applied]:
        """`plan` set and read back; each setting the driver did not take logged once."""
        with opencv_quiet():  # its "can't set property" lines: ours say more
            applied = apply_settings(cap, plan)
        for a in applied:
            if not a.accepted and a.setting.name not in self._refused:
                self._refused[a.setting.name] = a.describe()
                log.warning(
                    "camera.setting_refused",
                    device=self.path,
                    property=a.setting.name,
                    wanted=a.setting.value,
                    got=a.got,
                    set_returned=a.set_ok,
                )
        return applied

    def notes(self) -> list[str]:
        """The settings the driver did not take, and the last exposure lock."""
        out = [f"the driver did not take {d}" for d in self._refused.values()]
        if self.lock_state is not None:
            out.append(self.lock_state.describe())
        return out

    # --- the exposure lock --------------------------------------------------------------------
    def _begin_sweep(self, timeout_s: float) -> None:
        if self._thread is None:
            raise HalError(f"camera {self.path} is not open: open() first")
        if self.light.locks:
            self._lock(timeout_s)

    def _lock(self, timeout_s: float) -> None:
        """Auto exposure (and white balance) run until the picture settles, then what they
        chose is held; within `timeout_s`. A camera that will not hold it stays on auto,
        with a warning: never raises."""
        deadline = time.monotonic() + timeout_s
        # the verify frame needs a few frame periods after the lock is set
        reserve_s = 4 * self._period_s + 0.2

        def left() -> float:
            return deadline - time.monotonic()

        try:
            self._held = []  # a reopen meanwhile starts on auto
            self._on_grabber(lambda cap: self._apply(cap, release_plan(self.light)), left())
            greys: list[float] = []
            start = time.monotonic()
            while left() > reserve_s and time.monotonic() - start < LOCK_SETTLE_MAX_S:
                greys.append(mean_grey(self._grab(max(left() - reserve_s, 0.05), None).image))
                if settled(greys, time.monotonic() - start):
                    break
            settle_s = time.monotonic() - start
            if not greys:
                self._fall_back(f"no time to let auto exposure settle ({timeout_s:g} s)")
                return
            names = ("exposure", "gain", "wb_temperature")
            read = self._on_grabber(lambda cap: read_controls(cap, names), left())
            if self.light.exposure == "lock" and read["exposure"] <= 0:
                self._fall_back(
                    f"the camera reports no exposure value (reads {read['exposure']:g})"
                )
                return
            plan = lock_plan(self.light, read)
            applied = self._on_grabber(lambda cap: self._apply(cap, plan), left())
            bad = [a for a in applied if not a.accepted]
            if any(a.setting.name in ("auto_exposure", "exposure") for a in bad):
                self._fall_back("the camera refused " + "; ".join(a.describe() for a in bad))
                return
            if any(a.setting.name in ("auto_wb", "wb_temperature") for a in bad):
                auto_wb = [Setting("auto_wb", 1.0)]
                self._on_grabber(lambda cap: self._apply(cap, auto_wb), left())
            after = self._grab(max(left(), 0.01), time.monotonic() + 2 * self._period_s)
            shift = shift_ev(greys[-1], mean_grey(after.image))
            if abs(shift) > LOCK_SHIFT_MAX_EV:
                self._fall_back(
                    f"locking changed the picture by {shift:+.1f} stops (mean grey "
                    f"{greys[-1]:.0f} -> {mean_grey(after.image):.0f}): the camera reports an "
                    "exposure it does not use"
                )
                return
        except HalError as err:
            self._fall_back(f"the camera gave no frames to lock on: {err}")
            return
        self._held = [a.setting for a in applied if a.accepted]
        values = {a.setting.name: a.got for a in applied if a.accepted}
        self.lock_state = LockState(True, values, round(settle_s, 2), greys[-1], shift)
        log.info(
            "camera.exposure_locked",
            device=self.path,
            settle_s=round(settle_s, 2),
            settled=settled(greys, settle_s),
            mean_grey=round(greys[-1], 1),
            shift_ev=round(shift, 2),
            **values,
        )

    def _fall_back(self, reason: str) -> None:
        """Auto exposure again (best effort), and said: a warning the first time."""
        self._held = []
        self.lock_state = LockState(False, reason=reason)
        with contextlib.suppress(HalError):
            self._on_grabber(lambda cap: self._apply(cap, release_plan(self.light)), 1.0)
        if reason not in self._warned:
            self._warned.add(reason)
            log.warning(
                "camera.lock_fallback", device=self.path, reason=reason, note="auto exposure"
            )
        else:
            log.info("camera.lock_fallback", device=self.path, reason=reason)
