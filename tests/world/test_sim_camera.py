"""The sim camera: renders at a registered pose source's true pose, honours timeouts."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from hal import sim_pose
from hal.camera import open_camera
from robotd.errors import HalError, HalTimeoutError, UrlError


class Robot:
    """A real (tiny) pose source: the robot stands where the test puts it."""

    def __init__(self) -> None:
        self.pose = sim_pose.TruePose("demo", "living", 0.1, -0.1, 37.0, False)

    def true_pose(self) -> sim_pose.TruePose:
        return self.pose


@pytest.fixture()
def robot() -> Iterator[Robot]:
    r = Robot()
    sim_pose.register("test-cam", r)
    yield r
    sim_pose.unregister("test-cam")


URL = "sim://?robot=test-cam&width=160&height=120&fps=50&seed=3"


def test_frame_has_the_requested_size(robot: Robot) -> None:
    """A grab returns a BGR frame of the URL's width and height."""
    with open_camera(URL) as cam:
        cam.open()
        assert (120, 160, 3) == cam.grab(2.0).image.shape


def test_frame_is_stamped_after_not_before(robot: Robot) -> None:
    """grab(not_before_s) returns a frame stamped at or after not_before_s."""
    with open_camera(URL) as cam:
        cam.open()
        not_before = time.monotonic() + 0.1
        assert cam.grab(2.0, not_before).stamp_s >= not_before


def test_frame_beyond_the_timeout_raises(robot: Robot) -> None:
    """A not_before beyond the timeout raises HalTimeoutError after the timeout."""
    with open_camera(URL) as cam:
        cam.open()
        with pytest.raises(HalTimeoutError):
            cam.grab(0.05, time.monotonic() + 5.0)


def test_same_seed_and_pose_give_the_same_frames(robot: Robot) -> None:
    """Two cameras with one seed show the same frames at the same poses."""
    frames = []
    for _ in range(2):
        with open_camera(URL) as cam:
            cam.open()
            frames.append([cam.grab(2.0).image.tobytes() for _ in range(2)])
    assert frames[0] == frames[1]


def test_a_reseeded_camera_shows_the_frames_of_its_seed_whatever_came_before(
    robot: Robot,
) -> None:
    """After `reseed(n)` the frames' noise is drawn from n: the same frames whether the
    camera grabbed none or several before, other frames for another n."""
    with open_camera(URL) as cam:
        cam.open()
        cam.reseed(11)
        fresh = cam.grab(2.0).image.tobytes()
        for _ in range(3):
            cam.grab(2.0)
        cam.reseed(11)
        again = cam.grab(2.0).image.tobytes()
        cam.reseed(12)
        other = cam.grab(2.0).image.tobytes()
    assert fresh == again
    assert fresh != other


def test_turning_changes_the_view(robot: Robot) -> None:
    """The camera renders at the true heading: turning 90 degrees changes the picture."""
    with open_camera(URL + "&imperfect=none") as cam:
        cam.open()
        before = cam.grab(2.0).image.astype(int)
        robot.pose = sim_pose.TruePose("demo", "living", 0.1, -0.1, 127.0, False)
        after = cam.grab(2.0).image.astype(int)
    assert float(np.abs(before - after).mean()) > 10.0


def test_pose_file_source(tmp_path: Path) -> None:
    """sim://?pose_file=PATH renders at the pose another process wrote."""
    path = tmp_path / "pose.json"
    sim_pose.write_pose_file(path, sim_pose.TruePose("demo", "office", 0.0, 0.0, 10.0, False))
    with open_camera(f"sim://?pose_file={path}&width=64&height=48") as cam:
        cam.open()
        assert (48, 64, 3) == cam.grab(2.0).image.shape


def test_missing_pose_source_is_a_hal_error() -> None:
    """Grabbing with no sim base registered under the name raises HalError."""
    with open_camera("sim://?robot=nobody&width=64&height=48") as cam:
        cam.open()
        with pytest.raises(HalError, match="nobody"):
            cam.grab(1.0)


def test_unknown_option_repeats_the_format() -> None:
    """A misspelt option is a UrlError listing the expected format."""
    with pytest.raises(UrlError, match="pose_file"):
        open_camera("sim://?robto=sim")


def test_close_twice_is_safe(robot: Robot) -> None:
    """close() may be called twice."""
    cam = open_camera(URL)
    cam.open()
    cam.close()
    cam.close()
    assert cam._closed


def test_grab_after_close_is_refused(robot: Robot) -> None:
    """A closed camera refuses to grab with HalError."""
    cam = open_camera(URL)
    cam.open()
    cam.close()
    with pytest.raises(HalError, match="closed"):
        cam.grab(1.0)


@pytest.mark.parametrize(
    ("url", "words"),
    [
        ("sim://?noise=1&noise=2", "['noise'] given more than once"),
        ("sim://?fps=inf", "option fps"),
        ("sim://?blur=inf", "option blur"),
        ("sim://?exposure=nan", "option exposure"),
        ("sim://?noise=-1", "option noise"),
        ("sim://?jpeg=101", "option jpeg"),
        ("sim://?env=2", "option env"),
        ("sim://?seed=-1", "option seed"),
        ("sim://?width=abc", "option width"),
        ("sim://?robot=", "option robot"),
        ("sim://?pose_file=", "option pose_file"),
        ("sim://?outage_after=-1", "options outage_after and outage_s"),
        ("sim://?outage_after=2&outage_s=x", "option outage_s"),
    ],
)
def test_bad_option_is_refused_naming_it(url: str, words: str) -> None:
    """check_camera_url refuses a sim camera option that is repeated, empty, not finite
    or out of range with a UrlError naming the URL's option (no traceback, no frame)."""
    from hal.camera import check_camera_url

    with pytest.raises(UrlError, match=re.escape(words)):
        check_camera_url(url)


def test_a_robot_outside_its_room_is_refused(robot: Robot) -> None:
    """A pose outside the place's room is a HalError naming the place, not a view of
    its walls from behind."""
    robot.pose = sim_pose.TruePose("demo", "living", 30.0, 0.0, 37.0, False)
    with open_camera(URL) as cam:
        cam.open()
        with pytest.raises(HalError, match=r"'living'.*outside its room"):
            cam.grab(1.0)


@pytest.mark.parametrize(("key", "value"), [("x_m", "a"), ("heading_deg", float("nan"))])
def test_a_bad_value_in_the_pose_file_is_a_hal_error(
    tmp_path: Path, key: str, value: object
) -> None:
    """A pose file whose number is a string (a TypeError in the renderer) or NaN (a blank
    frame) makes grab raise HalError naming the key."""
    path = tmp_path / "pose.json"
    pose = {"world": "demo", "place": "office", "x_m": 0.0, "y_m": 0.0, "heading_deg": 10.0}
    path.write_text(json.dumps({**pose, key: value, "moving": False}))
    with open_camera(f"sim://?pose_file={path}&width=64&height=48") as cam:
        cam.open()
        with pytest.raises(HalError, match=f"{key} must be a finite number"):
            cam.grab(2.0)


def test_an_outage_times_grabs_out_once_then_frames_come_again(robot: Robot) -> None:
    """outage_after=2&outage_s=0.4: two frames, then grabs time out for 0.4 s (a USB camera
    unplugged and back), then frames again, and no second outage."""
    with open_camera(URL + "&outage_after=2&outage_s=0.4") as cam:
        cam.open()
        cam.grab(1.0)
        cam.grab(1.0)
        t0 = time.monotonic()
        with pytest.raises(HalTimeoutError, match=re.escape("an outage of 0.4 s after 2 frames")):
            cam.grab(0.1)
        cam.grab(1.0)  # waited out within its timeout
        late = time.monotonic() - t0
        shapes = [cam.grab(0.5).image.shape for _ in range(3)]
    assert (True, [(120, 160, 3)] * 3) == (0.35 < late < 1.0, shapes)
