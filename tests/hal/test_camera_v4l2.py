"""The V4L2/file camera, tested with video files written by cv2.VideoWriter; a real device
is tested only when HAL_TEST_V4L2_DEVICE names one (e.g. /dev/video0)."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from hal.camera import open_camera
from hal.camera.v4l2 import V4l2Camera
from robotd.errors import DeviceBusyError, DeviceNotFoundError, HalTimeoutError, UrlError


def _video(path: Path, frames: int = 10, size: tuple[int, int] = (160, 120)) -> Path:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, size)
    for i in range(frames):
        img = np.full((size[1], size[0], 3), (i * 20) % 256, np.uint8)
        w.write(img)
    w.release()
    return path


def test_file_grab_gives_frame_of_video_size(tmp_path: Path) -> None:
    """A frame from a video file has the file's size, as BGR uint8."""
    with open_camera(f"file://{_video(tmp_path / 'v.avi')}") as cam:
        cam.open(timeout_s=5)
        f = cam.grab(timeout_s=2)
    assert (160, 120, np.dtype(np.uint8)) == (f.width, f.height, f.image.dtype)


def test_grab_drops_frames_before_not_before(tmp_path: Path) -> None:
    """grab(not_before_s=t) returns a frame stamped a frame period or more after t."""
    with open_camera(f"file://{_video(tmp_path / 'v.avi')}?fps=30") as cam:
        cam.open(timeout_s=5)
        rest = time.monotonic() + 0.1
        f = cam.grab(timeout_s=2, not_before_s=rest)
    assert f.stamp_s >= rest + 1 / 30


def test_frames_are_sequenced(tmp_path: Path) -> None:
    """Consecutive grabs return increasing sequence numbers."""
    with open_camera(f"file://{_video(tmp_path / 'v.avi')}") as cam:
        cam.open(timeout_s=5)
        a = cam.grab(timeout_s=2)
        b = cam.grab(timeout_s=2)
    assert b.seq > a.seq


def test_frames_are_decoded_only_for_a_waiting_grab(tmp_path: Path) -> None:
    """The grabber takes every frame from the source but decodes only the one a grab()
    waits for (and the first, at open): robotd keeps its camera open while idle, and
    decoding frames nobody asked for is CPU the robot's PC does not have."""
    with open_camera(f"file://{_video(tmp_path / 'v.avi', frames=30)}?fps=60") as cam:
        cam.open(timeout_s=5)
        time.sleep(0.5)  # about 30 frames come and go
        f = cam.grab(timeout_s=2)
        g = cam.grab(timeout_s=2)
    assert isinstance(cam, V4l2Camera)
    assert f.seq > 20 and g.seq > f.seq  # every frame taken from the source, and counted
    assert 3 == cam.decoded  # the first and the two grabbed: not the 20 and more between
    assert (120, 160) == f.image.shape[:2]


def test_file_loops_by_default(tmp_path: Path) -> None:
    """A short file keeps delivering frames past its end (loop=1)."""
    with open_camera(f"file://{_video(tmp_path / 'v.avi', frames=3)}?fps=60") as cam:
        cam.open(timeout_s=5)
        time.sleep(0.2)
        f = cam.grab(timeout_s=2)
    assert f.seq > 3


def test_file_without_loop_ends_with_timeout(tmp_path: Path) -> None:
    """With loop=0 a grab after the end raises HalTimeoutError saying the video ended."""
    with open_camera(f"file://{_video(tmp_path / 'v.avi', frames=3)}?loop=0&fps=60") as cam:
        cam.open(timeout_s=5)
        time.sleep(0.3)
        with pytest.raises(HalTimeoutError, match="ended"):
            cam.grab(timeout_s=1)


def test_missing_file_is_not_found(tmp_path: Path) -> None:
    """A missing video file raises DeviceNotFoundError naming it."""
    cam = open_camera(f"file://{tmp_path}/none.avi")
    with pytest.raises(DeviceNotFoundError, match=r"none\.avi"):
        cam.open(timeout_s=1)


def test_missing_v4l2_device_is_not_found() -> None:
    """A missing /dev/video device raises DeviceNotFoundError naming it."""
    cam = open_camera("v4l2:///dev/video-none-42?width=640&height=480")
    with pytest.raises(DeviceNotFoundError, match="/dev/video-none-42"):
        cam.open(timeout_s=1)


def test_non_camera_device_is_busy_error(tmp_path: Path) -> None:
    """A path that exists but is no capture device raises DeviceBusyError."""
    fake = tmp_path / "video9"
    fake.write_text("not a camera")
    cam = open_camera(f"v4l2://{fake}")
    with pytest.raises(DeviceBusyError, match="cannot open"):
        cam.open(timeout_s=1)


def test_a_device_opencv_cannot_open_leaves_only_our_error(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """OpenCV's own `[ WARN:0@...]` lines are silenced while it opens (ours names the
    device), and its log level is as it was afterwards."""
    fake = tmp_path / "video9"
    fake.write_text("not a camera")
    before = cv2.utils.logging.getLogLevel()
    cam = open_camera(f"v4l2://{fake}")
    with pytest.raises(DeviceBusyError, match=f"{fake} exists but OpenCV cannot open it"):
        cam.open(timeout_s=1)
    assert ("", before) == (capfd.readouterr().err, cv2.utils.logging.getLogLevel())


def test_unknown_option_lists_valid() -> None:
    """A misspelt option is an error that lists the valid ones."""
    with pytest.raises(UrlError, match="valid options: width, height, fps, exposure"):
        open_camera("v4l2:///dev/video0?widht=640")


def test_close_twice_is_safe(tmp_path: Path) -> None:
    """close() can be called twice."""
    cam = open_camera(f"file://{_video(tmp_path / 'v.avi')}")
    cam.open(timeout_s=5)
    cam.close()
    cam.close()
    assert cam._closed


def test_fifo_source_is_refused_within_the_timeout(tmp_path: Path) -> None:
    """A file:// source that is a FIFO with no writer raises DeviceBusyError instead of
    blocking open(timeout_s) for ever."""
    fifo = tmp_path / "pipe.avi"
    os.mkfifo(fifo)
    cam = open_camera(f"file://{fifo}")
    errors: list[BaseException] = []

    def go() -> None:
        try:
            cam.open(timeout_s=1)
        except BaseException as err:
            errors.append(err)

    t = threading.Thread(target=go, daemon=True)
    t.start()
    t.join(3)
    assert [DeviceBusyError] == [type(e) for e in errors]


def test_failed_configure_releases_the_device(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """When setting up an opened V4L2 device fails, open() releases it (no device left
    busy). No /dev/video here, so the capture is a stub that opens."""
    import hal.camera.v4l2 as v4l2

    live: list[int] = []

    class StubCapture:
        def __init__(self, *_: object) -> None:
            live.append(1)

        def isOpened(self) -> bool:
            return True

        def set(self, *_: object) -> bool:
            raise cv2.error("the driver refused a setting")

        def release(self) -> None:
            live.pop()

    dev = tmp_path / "video0"
    dev.write_text("")
    monkeypatch.setattr(v4l2.cv2, "VideoCapture", StubCapture)
    cam = open_camera(f"v4l2://{dev}?width=640")
    with pytest.raises(cv2.error):
        cam.open(timeout_s=1)
    cam.close()
    assert [] == live


@pytest.mark.skipif(
    not os.environ.get("HAL_TEST_V4L2_DEVICE"), reason="set HAL_TEST_V4L2_DEVICE=/dev/videoN"
)
def test_real_device_grabs_requested_size() -> None:
    """A real camera delivers a fresh 640x480 frame."""
    dev = os.environ["HAL_TEST_V4L2_DEVICE"]
    with open_camera(f"v4l2://{dev}?width=640&height=480&fps=15") as cam:
        cam.open(timeout_s=5)
        f = cam.grab(timeout_s=3)
    assert (640, 480) == (f.width, f.height)
