"""The camera contract, and `open_camera(url)` which picks a backend by URL scheme.

Backends (imported lazily):
- ``v4l2:///dev/video0?width=640&height=480&fps=15``  a V4L2 camera through OpenCV (hal.camera.v4l2;
  ``exposure=lock`` holds one exposure a sweep: `begin_sweep`)
- ``file:///path/video.mp4``                           frames from a video file (tests, replays)
- ``sim://?robot=sim`` or ``sim://?pose_file=PATH``     renders the sim world at the sim
  base's true pose (hal.camera.sim)
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass

import numpy as np

from hal.device import Device, load_backend

_BACKENDS = {
    "v4l2": "hal.camera.v4l2:V4l2Camera",
    "file": "hal.camera.v4l2:V4l2Camera",
    "sim": "hal.camera.sim:SimCamera",
}


@dataclass(frozen=True)
class Frame:
    """One image: BGR uint8 HxWx3, taken at `stamp_s` (time.monotonic())."""

    image: np.ndarray
    stamp_s: float
    seq: int

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])


class Camera(Device):
    """A camera. A context manager; `close()` is safe to call twice."""

    def open(self, timeout_s: float = 5.0) -> None:
        """Open the device. Raises DeviceNotFoundError, DeviceBusyError, HalTimeoutError."""
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        self._open(timeout_s)

    def grab(self, timeout_s: float = 2.0, not_before_s: float | None = None) -> Frame:
        """A frame taken at or after `not_before_s` (time.monotonic(); default: now), so
        frames buffered while the robot was still turning are dropped.
        Raises HalTimeoutError when none comes within `timeout_s`."""
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        return self._grab(timeout_s, not_before_s)

    def begin_sweep(self, timeout_s: float = 5.0) -> None:
        """Called before a sweep's first frame, the robot still. A camera that holds its
        exposure for a sweep (v4l2 ``exposure=lock``) lets auto exposure settle, then locks
        exposure, gain and white balance until the next begin_sweep, so a sweep's frames
        share one exposure; others do nothing. Returns within `timeout_s`; a camera that
        will not lock stays on auto exposure with a warning (no error). Raises HalError
        when the camera is not open."""
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        self._begin_sweep(timeout_s)

    def notes(self) -> list[str]:
        """What became of the camera's settings, for a bring-up check to print (a setting
        the driver refused, the exposure a lock holds); none by default."""
        return []

    def _begin_sweep(self, timeout_s: float) -> None:
        return None

    @abstractmethod
    def _open(self, timeout_s: float) -> None: ...

    @abstractmethod
    def _grab(self, timeout_s: float, not_before_s: float | None) -> Frame: ...


def open_camera(url: str) -> Camera:
    """Make (not open) the camera backend named by `url`'s scheme."""
    return load_backend(  # type: ignore[return-value]
        "camera",
        url,
        _BACKENDS,
        "v4l2:///dev/video0?width=640&height=480, file:///path/video.mp4, sim://",
    )


def check_camera_url(url: str) -> None:
    """Parse `url` as its backend does, opening no device (a camera backend only parses
    its URL until open()). Raises UrlError saying what is wrong."""
    open_camera(url).close()
