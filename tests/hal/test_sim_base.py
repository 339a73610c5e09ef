"""The sim base's own behaviour: drift between odometry and truth, seeds, the pose feed."""

from __future__ import annotations

from hal import sim_pose
from hal.base import open_base
from hal.sim_pose import FilePoseSource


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
    with open_base("sim://?robot=cam-test&place=hall&heading=12.5") as base:
        base.connect()
        pose = sim_pose.lookup("cam-test").true_pose()
    assert ("hall", 12.5) == (pose.place, pose.heading_deg)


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
    import time

    with open_base("sim://?speed=8") as base:
        base.connect()
        t = time.monotonic()
        base.rotate_by(90)
        assert time.monotonic() - t < 0.5
