"""The V4L2 camera's light settings (exposure, wb, gain) and the exposure lock: the URL
options and the settings plan tested directly, each setting read back after it is set
(a video file's capture is a real one that refuses every control), and a lock that falls
back to auto exposure on a camera that will not hold one. A real device is tested only
when HAL_TEST_V4L2_DEVICE names one (e.g. /dev/video0)."""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from structlog.testing import capture_logs

from hal.camera import check_camera_url, open_camera
from hal.camera.v4l2 import V4l2Camera
from hal.camera.v4l2_controls import (
    LOCK_SETTLE_MIN_S,
    Applied,
    LightOptions,
    Setting,
    apply_settings,
    light_plan,
    lock_plan,
    mean_grey,
    parse_light,
    release_plan,
    settled,
    shift_ev,
)
from robotd.errors import HalError, UrlError

DEVICE = os.environ.get("HAL_TEST_V4L2_DEVICE")
needs_device = pytest.mark.skipif(not DEVICE, reason="set HAL_TEST_V4L2_DEVICE=/dev/videoN")


def _light(url: str) -> LightOptions:
    return V4l2Camera(url).light


def _video(path: Path, grey: int = 100, frames: int = 30) -> Path:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (160, 120))
    for _ in range(frames):
        w.write(np.full((120, 160, 3), grey, np.uint8))
    w.release()
    return path


# --- the URL options ---------------------------------------------------------------------------
def test_exposure_defaults_to_auto_and_leaves_wb_and_gain_alone() -> None:
    """Without options exposure is auto and white balance and gain are the driver's."""
    assert LightOptions("auto", None, "", None, "", None) == _light("v4l2:///dev/video0")


def test_exposure_lock_locks_white_balance_and_gain_too() -> None:
    """exposure=lock holds white balance and gain with the exposure unless told otherwise."""
    light = _light("v4l2:///dev/video0?exposure=lock")
    assert ("lock", "lock", "lock") == (light.exposure, light.wb, light.gain)


def test_lock_with_a_fixed_white_balance() -> None:
    """exposure=lock&wb=4600 holds the exposure and gain and sets 4600 K."""
    light = _light("v4l2:///dev/video0?exposure=lock&wb=4600")
    assert ("lock", "manual", 4600.0, "lock") == (
        light.exposure,
        light.wb,
        light.wb_kelvin,
        light.gain,
    )


def test_manual_values_parse() -> None:
    """exposure=150&wb=5000&gain=0 are manual values."""
    light = _light("v4l2:///dev/video0?exposure=150&wb=5000&gain=0")
    assert (150.0, 5000.0, 0.0) == (light.exposure_value, light.wb_kelvin, light.gain_value)


@pytest.mark.parametrize(
    ("url", "words"),
    [
        ("v4l2:///dev/video0?exposure=fast", "exposure in '...' must be auto or lock or a number"),
        ("v4l2:///dev/video0?exposure=", "exposure in"),
        ("v4l2:///dev/video0?exposure=-5", "exposure in"),
        ("v4l2:///dev/video0?exposure=inf", "exposure in"),
        ("v4l2:///dev/video0?wb=warm", "wb in '...' must be auto or lock or a colour temperature"),
        ("v4l2:///dev/video0?gain=auto", "gain in '...' must be lock or a number"),
        ("v4l2:///dev/video0?wb=lock", "wb=lock and gain=lock need exposure=lock"),
        ("v4l2:///dev/video0?exposure=100&gain=lock", "need exposure=lock"),
    ],
)  # fmt: skip
def test_a_bad_light_option_is_refused_by_check(url: str, words: str) -> None:
    """check_camera_url refuses a light option open() could not use, saying what it takes."""
    with pytest.raises(UrlError, match=re.escape(words).replace("'\\.\\.\\.'", "'.*'")):
        check_camera_url(url)


def test_the_light_options_are_listed_as_valid() -> None:
    """A misspelt option's error lists wb and gain among the valid ones."""
    with pytest.raises(UrlError, match="valid options: width, height, fps, exposure, wb, gain"):
        check_camera_url("v4l2:///dev/video0?exposur=lock")


# --- the settings plan -------------------------------------------------------------------------
def test_an_open_sets_format_size_rate_buffer_then_auto_exposure() -> None:
    """The default open plan: size, rate, one buffer, auto exposure; nothing on wb or gain."""
    plan = V4l2Camera("v4l2:///dev/video0?width=640&height=480&fps=15").settings_plan()
    assert [
        Setting("width", 640),
        Setting("height", 480),
        Setting("fps", 15),
        Setting("buffersize", 1),
        Setting("auto_exposure", 3),
    ] == plan


def test_a_lock_opens_on_the_automatics() -> None:
    """exposure=lock opens with auto exposure and auto white balance on (they settle first)."""
    assert [Setting("auto_exposure", 3), Setting("auto_wb", 1)] == light_plan(
        _light("v4l2:///dev/video0?exposure=lock")
    )


def test_manual_values_turn_the_automatics_off_first() -> None:
    """Manual exposure and temperature come after their automatics are turned off: a UVC
    camera ignores a manual exposure while auto exposure is on."""
    assert [
        Setting("auto_exposure", 1),
        Setting("exposure", 150),
        Setting("gain", 0),
        Setting("auto_wb", 0),
        Setting("wb_temperature", 5000),
    ] == light_plan(_light("v4l2:///dev/video0?exposure=150&wb=5000&gain=0"))


def test_the_lock_holds_what_was_read() -> None:
    """The lock sets the exposure, gain and temperature read under the automatics."""
    read = {"exposure": 156.0, "gain": 12.0, "wb_temperature": 4650.0}
    assert [
        Setting("auto_exposure", 1),
        Setting("exposure", 156),
        Setting("gain", 12),
        Setting("auto_wb", 0),
        Setting("wb_temperature", 4650),
    ] == lock_plan(_light("v4l2:///dev/video0?exposure=lock"), read)


def test_a_release_hands_back_only_what_is_locked() -> None:
    """The next sweep's release turns on the automatics of what was locked only."""
    light = _light("v4l2:///dev/video0?exposure=lock&wb=4600")
    assert [Setting("auto_exposure", 3)] == release_plan(light)


@pytest.mark.parametrize(
    ("applied", "accepted"),
    [
        (Applied(Setting("exposure", 156), True, 156.0), True),
        (Applied(Setting("fps", 15), True, 15.0), True),
        (Applied(Setting("exposure", 5000), True, 2047.0), False),  # clamped to the range
        (Applied(Setting("auto_exposure", 1), True, 3.0), False),  # set() said yes, reads no
        (Applied(Setting("gain", 0), False, 0.0), False),
        (Applied(Setting("fourcc", cv2.VideoWriter.fourcc(*"MJPG")), True, 1196444237.0), True),
    ],
)
def test_a_setting_is_taken_only_when_it_reads_back(applied: Applied, accepted: bool) -> None:
    """A setting counts as taken when set() succeeded and the value reads back (rounding
    allowed), not when set() alone says so."""
    assert accepted == applied.accepted


def test_a_refusal_says_what_was_wanted_and_read() -> None:
    """A refused setting's wording names the property, the value wanted and the one read."""
    assert "exposure=5000 (reads 2047)" == Applied(Setting("exposure", 5000), True, 2047).describe()


def test_settling_needs_the_minimum_time() -> None:
    """Three steady frames before LOCK_SETTLE_MIN_S are not yet settled."""
    assert not settled([100.0, 100.0, 100.0], LOCK_SETTLE_MIN_S - 0.1)


def test_three_steady_frames_are_settled() -> None:
    """The last three frames within 3 % of one another are settled."""
    assert settled([40.0, 90.0, 118.0, 120.0, 121.0], 0.8)


def test_a_picture_still_brightening_is_not_settled() -> None:
    """Frames still moving by more than 3 % are not settled."""
    assert not settled([60.0, 80.0, 100.0, 120.0], 0.8)


def test_a_shift_is_measured_in_stops() -> None:
    """Half the grey is about one stop down."""
    assert -1.0 == pytest.approx(shift_ev(127.0, 63.0))


def test_mean_grey_of_a_flat_frame() -> None:
    """A frame of one grey level has that mean grey."""
    assert 77.0 == mean_grey(np.full((480, 640, 3), 77, np.uint8))


# --- against a real capture that has no controls ----------------------------------------------
def test_every_setting_is_read_back(tmp_path: Path) -> None:
    """apply_settings sets and reads back each setting: a video file's capture refuses
    the exposure controls, and each refusal carries what it reads."""
    cap = cv2.VideoCapture(str(_video(tmp_path / "v.avi")))
    try:
        done = apply_settings(cap, [Setting("auto_exposure", 1), Setting("exposure", 150)])
    finally:
        cap.release()
    assert [("auto_exposure", False), ("exposure", False)] == [
        (a.setting.name, a.accepted) for a in done
    ]


def _locking_file_camera(path: Path) -> V4l2Camera:
    """A camera on a video file with the light options of exposure=lock: the file's capture
    is a real one that refuses every control, as a webcam without manual exposure does."""
    cam = V4l2Camera(f"file://{path}?fps=30")
    cam.light = parse_light("v4l2:///dev/video0?exposure=lock", {"exposure": "lock"})
    return cam


def test_a_lock_the_camera_refuses_falls_back_to_auto(tmp_path: Path) -> None:
    """begin_sweep on a camera with no exposure controls lets it settle, then falls back
    to auto exposure, says why in notes(), and raises nothing."""
    with _locking_file_camera(_video(tmp_path / "v.avi")) as cam:
        cam.open(timeout_s=5)
        t = time.monotonic()
        cam.begin_sweep(timeout_s=5)
        took_s = time.monotonic() - t
        notes = cam.notes()
    assert cam.lock_state is not None and not cam.lock_state.locked
    assert "exposure lock fell back to auto exposure: the camera reports no exposure" in notes[-1]
    assert LOCK_SETTLE_MIN_S <= took_s < 5


def test_each_refusal_and_fallback_is_warned_once(tmp_path: Path) -> None:
    """Two sweeps on a camera that refuses the lock warn once per refused setting and once
    for the fallback; the second sweep's fallback is an info line."""
    with _locking_file_camera(_video(tmp_path / "v.avi")) as cam:
        cam.open(timeout_s=5)
        with capture_logs() as logs:
            cam.begin_sweep(timeout_s=5)
            cam.begin_sweep(timeout_s=5)
    said = [(e["event"], e["log_level"], e.get("property")) for e in logs]
    assert [
        ("camera.setting_refused", "warning", "auto_exposure"),
        ("camera.setting_refused", "warning", "auto_wb"),
        ("camera.lock_fallback", "warning", None),
        ("camera.lock_fallback", "info", None),
    ] == said


def test_a_lock_is_bounded_by_its_timeout(tmp_path: Path) -> None:
    """begin_sweep with too little time to settle returns within it, on auto exposure."""
    with _locking_file_camera(_video(tmp_path / "v.avi")) as cam:
        cam.open(timeout_s=5)
        t = time.monotonic()
        cam.begin_sweep(timeout_s=0.2)
        took_s = time.monotonic() - t
    assert cam.lock_state is not None and not cam.lock_state.locked
    assert took_s < 1.5  # the timeout, and the best-effort release's second at most


def test_begin_sweep_does_nothing_without_a_lock(tmp_path: Path) -> None:
    """begin_sweep on an auto-exposure camera returns at once and notes nothing."""
    with open_camera(f"file://{_video(tmp_path / 'v.avi')}") as cam:
        cam.open(timeout_s=5)
        t = time.monotonic()
        cam.begin_sweep(timeout_s=5)
        assert (time.monotonic() - t < 0.1, []) == (True, cam.notes())


def test_begin_sweep_before_open_is_an_error(tmp_path: Path) -> None:
    """begin_sweep on a V4L2 camera not yet opened raises HalError saying so."""
    cam = open_camera(f"file://{_video(tmp_path / 'v.avi')}")
    with pytest.raises(HalError, match="not open"):
        cam.begin_sweep(timeout_s=1)


# --- a real device -----------------------------------------------------------------------------
@needs_device
def test_real_device_reads_back_its_settings() -> None:
    """A real camera opened with exposure=lock either holds a lock (every frame of the
    sweep within a third of a stop of the first) or says why it fell back to auto."""
    with open_camera(f"v4l2://{DEVICE}?width=640&height=480&fps=15&exposure=lock") as cam:
        cam.open(timeout_s=8)
        cam.begin_sweep(timeout_s=5)
        assert isinstance(cam, V4l2Camera) and cam.lock_state is not None
        greys = [mean_grey(cam.grab(timeout_s=3).image) for _ in range(10)]
    if cam.lock_state.locked:
        assert max(abs(shift_ev(greys[0], g)) for g in greys) < 0.33
    else:
        assert cam.lock_state.reason
