"""A V4L2 camera's settings: what its URL asks the driver for, whether the driver did it,
and the exposure lock's decisions. Pure but for `apply_settings`, which sets each setting
on a cv2.VideoCapture and reads it back.

Options (hal.camera.v4l2 parses them from the URL):

    exposure=auto | lock | N    auto exposure (the default); lock: auto exposure settles,
                                then its exposure is held (per sweep: Camera.begin_sweep);
                                N: manual, in the driver's units (typically 100 us)
    wb=auto | lock | K          auto white balance; lock: held with the exposure; K: a colour
                                temperature in kelvin. Default: lock with exposure=lock,
                                else as the driver has it
    gain=lock | N               lock: held with the exposure; N: the driver's units.
                                Default: lock with exposure=lock, else as the driver has it

OpenCV's V4L2 backend passes values through raw: CAP_PROP_AUTO_EXPOSURE is V4L2's
exposure_auto (1 manual, 3 aperture priority), CAP_PROP_EXPOSURE exposure_absolute,
CAP_PROP_AUTO_WB white_balance_temperature_auto, CAP_PROP_WB_TEMPERATURE the temperature.
A driver that refuses a setting (or clamps it) says so only when it is read back:
`cap.set` returns True for a value the driver then ignores on many UVC cameras.
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from robotd.errors import UrlError

AUTO_EXPOSURE_ON = 3.0  # V4L2_EXPOSURE_APERTURE_PRIORITY
AUTO_EXPOSURE_OFF = 1.0  # V4L2_EXPOSURE_MANUAL
LOCK_SETTLE_MIN_S = 0.5  # auto exposure given at least this long before it is read
LOCK_SETTLE_MAX_S = 3.0  # and locked after this long even if it still moves
LOCK_SHIFT_MAX_EV = 1.0  # a lock that changes the picture more than this is a false one

# OpenCV's log level is the whole process's: one open at a time sets and restores it, so
# two cameras (or a grabber's reopen beside an open) cannot restore each other's level
_CV_LOG_LOCK = threading.Lock()

PROPS = {
    "fourcc": cv2.CAP_PROP_FOURCC,
    "width": cv2.CAP_PROP_FRAME_WIDTH,
    "height": cv2.CAP_PROP_FRAME_HEIGHT,
    "fps": cv2.CAP_PROP_FPS,
    "buffersize": cv2.CAP_PROP_BUFFERSIZE,
    "auto_exposure": cv2.CAP_PROP_AUTO_EXPOSURE,
    "exposure": cv2.CAP_PROP_EXPOSURE,
    "gain": cv2.CAP_PROP_GAIN,
    "auto_wb": cv2.CAP_PROP_AUTO_WB,
    "wb_temperature": cv2.CAP_PROP_WB_TEMPERATURE,
}


@dataclass(frozen=True)
class Setting:
    """One control to set: its name (a key of PROPS) and the value wanted."""

    name: str
    value: float


@dataclass(frozen=True)
class Applied:
    """A setting as the driver took it: what `set` returned and what reads back."""

    setting: Setting
    set_ok: bool
    got: float

    @property
    def accepted(self) -> bool:
        """Whether the driver holds the value wanted (within its rounding)."""
        want = self.setting.value
        if self.setting.name == "fourcc":
            return self.set_ok and int(self.got) & 0xFFFFFFFF == int(want)
        return self.set_ok and abs(self.got - want) <= max(0.5, 0.01 * abs(want))

    def describe(self) -> str:
        """`name=wanted` and what it reads, for a log or `hal check`."""
        want, got = _show(self.setting.name, self.setting.value), _show(self.setting.name, self.got)
        refused = "" if self.set_ok else ", set() refused"
        return f"{self.setting.name}={want} (reads {got}{refused})"


def _show(name: str, value: float) -> str:
    if name == "fourcc" and value > 0:
        code = int(value) & 0xFFFFFFFF
        return repr("".join(chr((code >> (8 * i)) & 0xFF) for i in range(4)))
    return f"{value:g}"


@dataclass(frozen=True)
class LightOptions:
    """The exposure, white-balance and gain options of a v4l2 URL: a mode ("auto",
    "lock", "manual" or "" for as the driver has it) and the manual value."""

    exposure: str = "auto"
    exposure_value: float | None = None
    wb: str = ""
    wb_kelvin: float | None = None
    gain: str = ""
    gain_value: float | None = None

    @property
    def locks(self) -> bool:
        """Whether anything is locked per sweep."""
        return "lock" in (self.exposure, self.wb, self.gain)


def parse_light(url: str, opts: dict[str, str]) -> LightOptions:
    """The exposure, wb and gain options of `url` (its parsed `opts`). Raises UrlError
    naming the option and the values it takes."""

    def mode(
        name: str, words: tuple[str, ...], what: str, default: str
    ) -> tuple[str, float | None]:
        text = opts.get(name, default)
        if text in words or text == "":
            return text, None
        expected = f"{name} in {url!r} must be {' or '.join(words)} or {what}, got {text!r}"
        try:
            value = float(text)
        except ValueError:
            raise UrlError(expected) from None
        if not math.isfinite(value) or value < 0:
            raise UrlError(expected)
        return "manual", value

    exposure, exposure_value = mode(
        "exposure", ("auto", "lock"), "a number (the driver's units, typically 100 us)", "auto"
    )
    if exposure == "":
        raise UrlError(f"exposure in {url!r} is empty: give auto, lock or a number")
    held = "lock" if exposure == "lock" else ""
    wb, wb_kelvin = mode("wb", ("auto", "lock"), "a colour temperature in K", held)
    gain, gain_value = mode("gain", ("lock",), "a number (the driver's units)", held)
    if "lock" in (wb, gain) and exposure != "lock":
        # held values are read at the exposure's lock: without one nothing would read them
        raise UrlError(f"wb=lock and gain=lock need exposure=lock, in {url!r}")
    return LightOptions(exposure, exposure_value, wb, wb_kelvin, gain, gain_value)


def light_plan(light: LightOptions) -> list[Setting]:
    """The settings an open applies before any lock: auto where a lock will read."""
    plan: list[Setting] = []
    if light.exposure in ("auto", "lock"):
        plan.append(Setting("auto_exposure", AUTO_EXPOSURE_ON))
    elif light.exposure_value is not None:
        plan += [
            Setting("auto_exposure", AUTO_EXPOSURE_OFF),
            Setting("exposure", light.exposure_value),
        ]
    if light.gain_value is not None:
        plan.append(Setting("gain", light.gain_value))
    if light.wb in ("auto", "lock"):
        plan.append(Setting("auto_wb", 1.0))
    elif light.wb_kelvin is not None:
        plan += [Setting("auto_wb", 0.0), Setting("wb_temperature", light.wb_kelvin)]
    return plan


def release_plan(light: LightOptions) -> list[Setting]:
    """The settings that hand what is locked back to the camera's automatics."""
    plan = []
    if light.exposure == "lock":
        plan.append(Setting("auto_exposure", AUTO_EXPOSURE_ON))
    if light.wb == "lock":
        plan.append(Setting("auto_wb", 1.0))
    return plan


def lock_plan(light: LightOptions, read: dict[str, float]) -> list[Setting]:
    """The settings that hold what the automatics chose (`read`: exposure, gain and
    wb_temperature as read back, the automatics on), the automatics off first: a UVC
    camera ignores a manual exposure while auto exposure is on."""
    plan = []
    if light.exposure == "lock":
        plan += [Setting("auto_exposure", AUTO_EXPOSURE_OFF), Setting("exposure", read["exposure"])]
    if light.gain == "lock":
        plan.append(Setting("gain", read["gain"]))
    if light.wb == "lock":
        plan += [Setting("auto_wb", 0.0), Setting("wb_temperature", read["wb_temperature"])]
    return plan


def settled(greys: Sequence[float], elapsed_s: float) -> bool:
    """Whether auto exposure has settled: LOCK_SETTLE_MIN_S gone and the last three
    frames' mean grey levels within 3 % (or 2 grey levels) of one another."""
    if elapsed_s < LOCK_SETTLE_MIN_S or len(greys) < 3:
        return False
    last = greys[-3:]
    return max(last) - min(last) <= max(2.0, 0.03 * max(last))


def shift_ev(before: float, after: float) -> float:
    """How far (stops) the picture's mean grey moved from `before` to `after` (0-255)."""
    return math.log2((after + 1.0) / (before + 1.0))


def mean_grey(image: np.ndarray) -> float:
    """A frame's mean grey level (0-255), from every 8th pixel: cheap at any size."""
    return float(image[::8, ::8].mean())


def apply_settings(cap: cv2.VideoCapture, plan: Sequence[Setting]) -> list[Applied]:
    """Set each setting of `plan` on `cap` in order and read it back. A cv2.error
    propagates (the caller releases the device)."""
    done = []
    for s in plan:
        ok = bool(cap.set(PROPS[s.name], s.value))
        done.append(Applied(s, ok, float(cap.get(PROPS[s.name]))))
    return done


def read_controls(cap: cv2.VideoCapture, names: Sequence[str]) -> dict[str, float]:
    """The controls `names` of `cap` as the driver reports them (0 or -1 where it has none)."""
    return {n: float(cap.get(PROPS[n])) for n in names}


@contextlib.contextmanager
def opencv_quiet() -> Iterator[None]:
    """OpenCV's own log silenced, its level as it was afterwards. Opening a path that is no
    capture device, cv2 prints `[ WARN:0@...] ... can't be used to capture by name` above
    the error we raise, which names the device and says what to check; setting a control
    the driver lacks, it prints a line our own log replaces."""
    with _CV_LOG_LOCK:
        old = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        try:
            yield
        finally:
            cv2.utils.logging.setLogLevel(old)
