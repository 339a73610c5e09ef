"""The sim base's own behaviour: drift between odometry and truth, seeds, the pose feed."""

from __future__ import annotations

import re
import threading
import time

import pytest

from hal import sim_pose
from hal.base import check_base_url, open_base
from hal.base.sim import SimBase
from hal.sim_pose import FilePoseSource
from robotd.errors import HalError, UrlError


def _sweep(url: str, steps: int = 6) -> tuple[float, float]:
    with open_base(url) as base:
        base.connect()
        for _ in range(steps):
            base.rotate_by(10)
        return base.status().pose.heading_deg, base.true_pose().heading_deg  # type: ignore[attr-defined]


def test_true_heading_drifts_from_odometry() -> None:
    """With the default error model the true heading differs from odometry after a sweep."""
    odo, true = _sweep("sim://?speed=8&heading=0&seed=2")
    assert abs(true - odo) > 0.5


def test_same_seed_repeats() -> None:
    """The same seed gives the same true headings."""
    url = "sim://?speed=8&seed=5&robot=r5"
    assert round(_sweep(url)[1], 6) == round(_sweep(url)[1], 6)


def test_no_error_model_tracks_exactly() -> None:
    """With zero error settings the true turn equals the commanded one."""
    odo, true = _sweep("sim://?speed=8&heading=37&rot_sd_deg=0&rot_bias_deg=0")
    assert (60.0, 97.0) == (round(odo, 3), round(true, 3))


def test_registers_for_the_sim_camera() -> None:
    """A connected sim base is found by its robot name, at its true start pose."""
    with open_base("sim://?robot=cam-test&place=hallway&heading=12.5") as base:
        base.connect()
        pose = sim_pose.lookup("cam-test").true_pose()
    assert ("hallway", 12.5) == (pose.place, pose.heading_deg)


def test_writes_pose_file(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """With pose_file the true pose is published for a camera in another process."""
    path = tmp_path / "pose.json"
    with open_base(f"sim://?pose_file={path}&x=1.5&y=-2&speed=8") as base:
        base.connect()
        base.rotate_by(10)
    pose = FilePoseSource(path).true_pose()
    assert (1.5, -2.0) == (pose.x_m, pose.y_m)


def test_speed_scales_time() -> None:
    """speed=8 makes a 90 deg turn take well under its real-time duration."""
    with open_base("sim://?speed=8") as base:
        base.connect()
        t = time.monotonic()
        base.rotate_by(90)
        assert time.monotonic() - t < 0.5


def test_pose_file_holds_the_final_pose_once_a_turn_returns(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Right after rotate_by returns the pose file says where the robot came to rest (a
    camera in another process renders it), not a pose from mid-turn."""
    path = tmp_path / "pose.json"
    url = f"sim://?pose_file={path}&speed=4&heading=0&rot_sd_deg=0&rot_bias_deg=0"
    with open_base(url) as base:
        base.connect()
        base.rotate_by(10)
        pose = FilePoseSource(path).true_pose()
    assert (10.0, False) == (round(pose.heading_deg, 6), pose.moving)


@pytest.mark.parametrize(
    ("url", "words"),
    [
        ("sim://?heading=10&heading=20", "['heading'] given more than once"),
        ("sim://?heading=nan", "heading"),
        ("sim://?x=inf", "option x"),
        ("sim://?y=abc", "option y"),
        ("sim://?rot_sd_deg=-1", "rot_sd_deg"),
        ("sim://?rot_bias_deg=nan", "rot_bias_deg"),
        ("sim://?speed=inf", "speed"),
        ("sim://?rot_accel=inf", "rot_accel"),
        ("sim://?seed=-3", "seed"),
        ("sim://?robot=", "robot"),
    ],
)
def test_bad_option_is_refused_naming_it(url: str, words: str) -> None:
    """check_base_url refuses a sim option that is repeated, not finite or out of range,
    naming it, instead of running with it."""
    with pytest.raises(UrlError, match=re.escape(words)):
        check_base_url(url)


def test_unwritable_pose_file_is_a_hal_error(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A pose file in a folder that does not exist fails connect() with HalError naming it."""
    path = tmp_path / "missing" / "pose.json"
    with (
        open_base(f"sim://?pose_file={path}") as base,
        pytest.raises(HalError, match=r"missing/pose\.json"),
    ):
        base.connect()


def test_closing_an_old_base_keeps_the_newer_one_of_its_name() -> None:
    """A base closed after another of its robot name connected leaves the newer one
    registered for the sim camera."""
    old = open_base("sim://?robot=twice&heading=1")
    old.connect()
    with open_base("sim://?robot=twice&heading=2") as new:
        new.connect()
        old.close()
        assert 2.0 == sim_pose.lookup("twice").true_pose().heading_deg


class _InterruptedSimBase(SimBase):
    """A sim base whose turn is hit by Ctrl-C in its third poll."""

    polls = 0

    def _check_safe(self, st) -> None:  # type: ignore[no-untyped-def]
        self.polls += 1
        if self.polls == 3:
            raise KeyboardInterrupt
        super()._check_safe(st)


def test_a_turn_ended_by_ctrl_c_leaves_the_base_stopped() -> None:
    """Whatever ends a turn early (here KeyboardInterrupt) leaves the base with nowhere
    to go, as the ARCOS driver does."""
    with _InterruptedSimBase("sim://?speed=4") as base:
        base.connect()
        with pytest.raises(KeyboardInterrupt):
            base.rotate_by(90)
        assert None is base.model.heading_target_deg


def test_a_turn_checked_before_a_stop_never_starts() -> None:
    """A turn whose start waits while stop() runs in another thread does not move the
    robot once stop() has returned: it raises SafetyStopError where it stands."""
    with open_base("sim://?speed=4&heading=37") as base:
        base.connect()
        errors: list[BaseException] = []

        def turn() -> None:
            try:
                base.rotate_by(90, timeout_s=5.0)
            except BaseException as err:
                errors.append(err)

        with base._motion_lock:  # a stop() in progress holds it while it counts itself
            worker = threading.Thread(target=turn)
            worker.start()
            time.sleep(0.1)
            base.stop()
        worker.join(5.0)
        assert (["SafetyStopError"], 37.0) == (
            [type(e).__name__ for e in errors],
            round(base.true_pose().heading_deg, 6),  # type: ignore[attr-defined]
        )


def test_a_turn_after_a_released_estop_enables_the_motors() -> None:
    """Once the e-stop is released a turn turns the motors back on and turns, as the
    ARCOS driver's ENABLE does, instead of refusing until a reconnect."""
    with open_base("sim://?speed=4&heading=0&rot_sd_deg=0&rot_bias_deg=0") as base:
        base.connect()
        base.inject_fault("estop")  # type: ignore[attr-defined]
        base.inject_fault("clear")  # type: ignore[attr-defined]
        st = base.rotate_by(10)
    assert (True, 10.0) == (st.motors_enabled, round(st.pose.heading_deg, 6))


def _poses(url: str, turn_deg: float) -> tuple[float, float]:
    """A base of `url` connected, turned by `turn_deg` and closed: (odometry, true) heading."""
    with open_base(url) as base:
        base.connect()
        if turn_deg:
            base.rotate_by(turn_deg)
        odo = base.status().pose.heading_deg
        return odo, base.true_pose().heading_deg  # type: ignore[attr-defined]


def test_with_state_a_base_made_again_finds_the_robot_where_it_was(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """`state=F`: a second base of the same URL (robotd restarted) starts at the first's
    true heading with its odometry counting on, as a real robot stays put and ARCOS keeps
    counting; without it, at the URL's heading and odometry 0."""
    url = f"sim://?speed=8&heading=37&seed=4&robot=st&state={tmp_path / 'robot.json'}"
    first = _poses(url, 90)
    again = _poses(url, 0)
    fresh = _poses("sim://?speed=8&heading=37&seed=4&robot=st", 0)
    assert first == again
    assert (0.0, 37.0) == fresh
    assert 90 == round(first[0])  # the turn was made, and kept


def test_with_state_a_robot_put_down_elsewhere_starts_afresh(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Another place (or x, y, heading, seed) in the URL is the robot carried elsewhere:
    its state file is not for it, and is written anew."""
    state = tmp_path / "robot.json"
    _poses(f"sim://?speed=8&place=kitchen&heading=0&robot=st&state={state}", 90)
    moved = _poses(f"sim://?speed=8&place=office&heading=0&robot=st&state={state}", 0)
    assert (0.0, 0.0) == moved
    assert "office" in state.read_text()


def test_a_state_file_the_base_did_not_write_is_refused_naming_it(tmp_path) -> None:  # type: ignore[no-untyped-def]
    state = tmp_path / "robot.json"
    state.write_text('{"placing": {}, "kept": {"true_heading_deg": "north"}}')
    with pytest.raises(HalError, match=re.escape(f"{state} is not a sim robot's state file")):
        SimBase(f"sim://?state={state}")
    state.write_text("{")
    with pytest.raises(HalError, match=re.escape(f"cannot read its state file {state}")):
        SimBase(f"sim://?state={state}")
