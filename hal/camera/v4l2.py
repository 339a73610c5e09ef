"""V4L2 cameras through OpenCV (CAP_V4L2), and video files for tests and replays.

    v4l2:///dev/video0?width=640&height=480&fps=15&exposure=auto
    v4l2:///dev/video0?width=640&height=480&exposure=lock
    v4l2:///dev/video0?exposure=150&wb=4600&gain=0&fourcc=MJPG
    file:///path/to/video.avi?loop=1&fps=15

v4l2 options: width, height, fps, exposure (``auto``, ``lock``, or an absolute value in
the driver's units, typically 100 us), wb (``auto``, ``lock`` or kelvin), gain (``lock`` or
the driver's units), fourcc (e.g. MJPG, YUYV); hal.camera.v4l2_controls says what each
sets. file options: loop (1: start again at the end, 0: end), fps (pace playback; default
the file's own rate). Sizes and rates must be > 0, and an option given twice is an error.
A file:// path must be a regular file: a FIFO or device would block the open with no
timeout.

Every setting is read back after it is set, and one the driver refused or changed is
logged once (`camera.setting_refused`, with the value wanted and the one it reads) and
listed by `notes()` (for `python -m hal check`). exposure=lock: at open, and again at each
`begin_sweep()`, auto exposure (and auto white balance) run until the picture's brightness
settles (0.5 to 3 s), then exposure, gain and white balance are read and set manually, so
every frame of a sweep has one exposure. A camera that refuses the manual exposure, reports
none, or whose picture the lock changes by more than a stop (one that reports an exposure
it does not use) stays on auto exposure, with a warning: a lock never fails an open.

A grabber thread takes every frame from the driver as it comes (cv2's grab: V4L2's
DQBUF), so the driver's buffers never hold old frames, and stamps each with
time.monotonic(). It decodes a frame (cv2's retrieve: the MJPEG decode or the YUYV
conversion, and a copy) only while a `grab()` waits for one: robotd keeps its camera open
for as long as it runs, and decoding the 15 frames a second nobody asked for is CPU the
robot's slow PC does not have (a 640x480 MJPEG frame takes 3.8 ms to decode here, so 6 %
of a core all the time). `grab()` waits (bounded) for a frame whose stamp is at least one
frame period after `not_before_s`, so its exposure began after the robot came to rest. A
v4l2 device that stops delivering (unplugged) is released and reopened when it comes back.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from typing import TypeVar
from urllib.parse import unquote, urlsplit

import cv2
import numpy as np
import structlog

from hal.camera import Camera, Frame
from hal.camera.v4l2_controls import Setting, light_plan, opencv_quiet, parse_light
from hal.camera.v4l2_lock import ExposureLock, LockState
from hal.device import url_options
from robotd.errors import DeviceBusyError, DeviceNotFoundError, HalError, HalTimeoutError, UrlError

log = structlog.get_logger(__name__)

_V4L2_OPTS = ("width", "height", "fps", "exposure", "wb", "gain", "fourcc")
_FILE_OPTS = ("loop", "fps")
FAILS_BEFORE_REOPEN = 10


_Num = TypeVar("_Num", int, float)
_T = TypeVar("_T")


def _number(url: str, opts: dict[str, str], name: str, kind: type[_Num]) -> _Num | None:
    """Option `name` of `url` as `kind`, None where it is not given; UrlError naming the
    option (not int()'s "invalid literal for int() with base 10") where it is no number."""
    if name not in opts:
        return None
    try:
        return kind(opts[name])
    except ValueError:
        what = "a whole number" if kind is int else "a number"
        raise UrlError(f"option {name} in {url!r} must be {what}, got {opts[name]!r}") from None


class V4l2Camera(ExposureLock, Camera):
    """A camera read through cv2.VideoCapture: a V4L2 device or a video file."""

    def __init__(self, url: str) -> None:
        super().__init__(url)
        parts = urlsplit(url)
        self.kind = parts.scheme
        opts = url_options(url)
        valid = _V4L2_OPTS if self.kind == "v4l2" else _FILE_OPTS
        unknown = sorted(set(opts) - set(valid))
        if unknown:
            raise UrlError(
                f"unknown option(s) {unknown} in {url!r}; valid options: {', '.join(valid)}"
            )
        if self.kind not in ("v4l2", "file") or parts.netloc or not parts.path:
            raise UrlError(
                f"bad camera URL {url!r}; expected v4l2:///dev/video0?width=640&height=480 "
                "or file:///path/video.avi (three slashes)"
            )
        self.path = unquote(parts.path)
        # Every option is checked here, not at open(): check_camera_url (and so
        # `python -m hal check`) must refuse what open() would, before anything moves.
        self.width = _number(url, opts, "width", int)
        self.height = _number(url, opts, "height", int)
        self.fps = _number(url, opts, "fps", float)
        for name, value in (("width", self.width), ("height", self.height), ("fps", self.fps)):
            if value is not None and not (math.isfinite(value) and value > 0):
                raise UrlError(f"option {name}={opts[name]} in {url!r} must be > 0")
        if opts.get("loop", "1") not in ("0", "1"):
            raise UrlError(f"option loop={opts['loop']!r} in {url!r} must be 0 or 1")
        self.loop = opts.get("loop", "1") == "1"
        self.light = parse_light(url, opts)
        self.fourcc = opts.get("fourcc")
        if self.fourcc is not None and len(self.fourcc) != 4:
            raise UrlError(f"fourcc in {url!r} must be 4 characters, e.g. MJPG")
        self._cap: cv2.VideoCapture | None = None
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._seq = 0
        self._ended = False
        # the earliest stamp each waiting grab() (and open()) accepts: a frame is decoded
        # only when one of them would take it
        self._waiting: list[float] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._period_s = 1.0 / 15
        self.reopens = 0
        self.decoded = 0  # frames decoded (retrieved): the first at open, then one a grab()
        # calls the grabber thread makes on the capture between frames: it alone uses it
        self._requests: list[tuple[Callable[[cv2.VideoCapture], object], Future[object]]] = []
        self._held: list[Setting] = []  # what a lock set, set again on a reopen
        self._refused: dict[str, str] = {}  # property -> what was wanted and read, logged once
        self._warned: set[str] = set()
        self.lock_state: LockState | None = None

    # --- opening ----------------------------------------------------------------------------
    def _make_capture(self) -> cv2.VideoCapture:
        if not os.path.exists(self.path):
            if self.kind == "file":
                raise DeviceNotFoundError(f"video file {self.path} does not exist")
            raise DeviceNotFoundError(f"no camera device {self.path} (is it plugged in?)")
        if not os.access(self.path, os.R_OK):
            raise DeviceBusyError(
                f"no permission to read {self.path} (are you in the video group?)"
            )
        if self.kind == "file" and not os.path.isfile(self.path):
            # A FIFO or a device would make cv2.VideoCapture block with no timeout (a
            # FIFO with no writer never opens): refused, so open(timeout_s) stays bounded.
            raise DeviceBusyError(
                f"{self.path} is not a regular file: file:// replays video files only"
            )
        with opencv_quiet():
            if self.kind == "file":
                cap = cv2.VideoCapture(self.path)
            else:
                cap = cv2.VideoCapture(self.path, cv2.CAP_V4L2)
            opened = cap.isOpened()
        if not opened:
            cap.release()
            raise DeviceBusyError(
                f"{self.path} exists but OpenCV cannot open it "
                + (
                    "(not a video file OpenCV reads)"
                    if self.kind == "file"
                    else "(busy in another program, or not a capture device)"
                )
            )
        if self.kind == "v4l2":
            try:
                self._configure(cap)
            except BaseException:
                cap.release()  # else the device stays busy for every later open
                raise
        fps = self.fps or cap.get(cv2.CAP_PROP_FPS) or 15.0
        self._period_s = 1.0 / (fps if 0 < fps < 1000 else 15.0)
        return cap

    def settings_plan(self) -> list[Setting]:
        """What an open sets, in order: format, size, rate, one driver buffer, then the
        light options (auto where a lock will read), then what a lock holds."""
        plan = []
        if self.fourcc:
            plan.append(Setting("fourcc", float(cv2.VideoWriter.fourcc(*self.fourcc))))
        plan += [
            Setting(name, float(value))
            for name, value in (("width", self.width), ("height", self.height), ("fps", self.fps))
            if value
        ]
        plan.append(Setting("buffersize", 1.0))  # fewer frames queued in the driver
        return plan + light_plan(self.light) + self._held

    def _configure(self, cap: cv2.VideoCapture) -> None:
        applied = self._apply(cap, self.settings_plan())
        log.info(
            "camera.settings",
            device=self.path,
            applied=[a.describe() for a in applied if a.accepted],
            refused=[a.describe() for a in applied if not a.accepted],
        )

    def _on_grabber(self, fn: Callable[[cv2.VideoCapture], _T], timeout_s: float) -> _T:
        """fn(capture), called by the grabber thread between two frames (it alone touches
        the capture). HalTimeoutError when it is not done within `timeout_s`, HalError
        while the device is lost."""
        fut: Future[object] = Future()
        with self._cond:
            self._requests.append((fn, fut))
        try:
            return fut.result(max(timeout_s, 0.01))  # type: ignore[return-value]
        except FutureTimeout:
            with self._cond:
                if (fn, fut) in self._requests:
                    self._requests.remove((fn, fut))
            raise HalTimeoutError(
                f"camera {self.path}: the grabber took no request within {timeout_s:g} s"
            ) from None

    def _serve(self, cap: cv2.VideoCapture | None) -> None:
        with self._cond:
            todo, self._requests = self._requests, []
        for fn, fut in todo:
            if cap is None:
                fut.set_exception(HalError(f"camera {self.path} is lost (reconnecting)"))
                continue
            try:
                fut.set_result(fn(cap))
            except Exception as err:  # handed to the caller, who raises it
                fut.set_exception(err)

    def _open(self, timeout_s: float) -> None:
        if self._closed:
            raise HalError(f"camera {self.url} is closed")
        if self._thread is not None:
            return
        deadline = time.monotonic() + timeout_s
        self._cap = self._make_capture()
        self._thread = threading.Thread(
            target=self._grabber, name=f"camera {self.path}", daemon=True
        )
        with self._cond:
            self._waiting.append(-math.inf)  # any first frame: it shows the camera delivers
        self._thread.start()
        with self._cond:
            try:
                if not self._cond.wait_for(
                    lambda: self._latest is not None or self._ended, timeout_s
                ):
                    raise HalTimeoutError(
                        f"camera {self.path} delivered no frame within {timeout_s} s"
                    )
            finally:
                self._waiting.remove(-math.inf)
        if self.light.locks and self.kind == "v4l2":
            # what is left of the open's time; a lock never fails the open
            self._lock(max(deadline - time.monotonic(), 0.01))

    # --- the grabber thread -----------------------------------------------------------------
    def _grabber(self) -> None:
        fails = 0
        next_at = time.monotonic()
        while not self._stop.is_set():
            cap = self._cap
            self._serve(cap)
            if cap is None:
                self._reopen()
                continue
            if self.kind == "file":  # pace playback like a live camera
                delay = next_at - time.monotonic()
                if delay > 0 and self._stop.wait(delay):
                    return
                next_at = max(next_at + self._period_s, time.monotonic() - self._period_s)
            ok = cap.grab()
            stamp = time.monotonic()
            if ok and not self._wanted(stamp):
                fails = 0
                self._count()
                continue
            image = cap.retrieve()[1] if ok else None
            if image is not None:
                fails = 0
                self._publish(np.ascontiguousarray(image), stamp)
                continue
            if self.kind == "file":
                if self.loop and cap.set(cv2.CAP_PROP_POS_FRAMES, 0) and cap.read()[0]:
                    cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    continue
                with self._cond:
                    self._ended = True
                    self._cond.notify_all()
                return
            fails += 1
            if fails >= FAILS_BEFORE_REOPEN:
                log.warning("camera.lost", device=self.path, note="unplugged? reopening")
                cap.release()
                self._cap = None
            else:
                self._stop.wait(0.02)

    def _reopen(self) -> None:
        try:
            self._cap = self._make_capture()
            self.reopens += 1
            log.info("camera.reopened", device=self.path)
        except HalError:
            self._stop.wait(0.5)

    def _wanted(self, stamp: float) -> bool:
        """Whether a waiting grab() would take a frame stamped `stamp`."""
        with self._cond:
            return any(stamp >= earliest for earliest in self._waiting)

    def _count(self) -> None:
        """A frame came and went undecoded: no one waited for it."""
        with self._cond:
            self._seq += 1

    def _publish(self, image: np.ndarray, stamp: float) -> None:
        with self._cond:
            self._seq += 1
            self.decoded += 1
            self._latest = Frame(image=image, stamp_s=stamp, seq=self._seq)
            self._cond.notify_all()

    # --- the contract -------------------------------------------------------------------------
    def _grab(self, timeout_s: float, not_before_s: float | None) -> Frame:
        if self._thread is None:
            raise HalError(f"camera {self.path} is not open: open() first")
        since = time.monotonic() if not_before_s is None else not_before_s
        # A frame whose read completed a full period after `since` was exposed after it.
        earliest = since + self._period_s

        def ready() -> bool:
            f = self._latest
            return self._ended or self._closed or (f is not None and f.stamp_s >= earliest)

        with self._cond:
            self._waiting.append(earliest)
            try:
                if not self._cond.wait_for(ready, timeout_s):
                    lost = " (device lost, reconnecting)" if self._cap is None else ""
                    raise HalTimeoutError(
                        f"no new frame from {self.path} within {timeout_s} s{lost}"
                    )
            finally:
                self._waiting.remove(earliest)
            f = self._latest
            if f is None or f.stamp_s < earliest:
                raise HalTimeoutError(
                    f"{self.path}: video ended" if self._ended else f"camera {self.path} was closed"
                )
            return f

    def _close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(2.0)
        if self._cap is not None:
            self._cap.release()
            self._cap = None
