"""A learn sweep whose robotd was SIGKILLed midway and started again, the Pioneer (the ARCOS
emulator on a pty, as behind a USB-serial adapter) power-cycled meanwhile or not. A robot
power-cycled counts its odometry from zero again: resumed across the jump, the frames to
come were stored off their true headings by it, without a word (a lab's walk: frames 14-35
stored 50 deg off). The sweep starts again from its first frame instead; a robot left alone
resumes as before."""

from __future__ import annotations

import re
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from hal.arcos import Cmd
from hal.arcos_emulator import ArcosEmulator, EmulatorOptions
from hal.kinematics import MotionLimits
from robotd.base_link import odometry_gap
from robotd.headings import wrap_deg
from robotd.stack import Stack, free_port, request, wait_for, wait_job

pytestmark = pytest.mark.timeout(120)

FRAMES, STEP_DEG = 8, 30.0
START_DEG = 37.0  # the robot's true heading when the emulator boots (its odometry reads 0)


class TurnLog(ArcosEmulator):
    """Notes its true heading at each DHEAD: the robot stands still there, on the frame
    taken before the turn (robotd's driver sends one DHEAD a turn, HEAD to correct)."""

    def __init__(self, opts: EmulatorOptions) -> None:
        super().__init__(opts)
        self.turned_from: list[float] = []

    def _command(self, cmd: int, arg: int | str | None) -> None:
        if cmd == Cmd.DHEAD:
            self.turned_from.append(self.true_pose().heading_deg)
        super()._command(cmd, arg)

    def power_cycle(self) -> None:
        """Off and on again: the session ends, the odometry reads (0, 0, 0) where the robot
        stands, and the robot waits for SYNC (usbrobot's poweroff, poweron)."""
        with self._lock:
            self._end_session("power off")
            self.model.reset_odometry()


@dataclass
class Rig:
    stack: Stack
    emu: TurnLog
    config: Path
    db: Path


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    """A Pioneer on a pty, a worker with an empty database (insecure, on 127.0.0.1) and
    robotd's config for them; robotd is started by the test."""
    pose = tmp_path / "pose.json"
    emu = TurnLog(
        EmulatorOptions(
            limits=MotionLimits(rot_vel_max_deg_s=200, rot_accel_deg_s2=600, rot_decel_deg_s2=600),
            sip_ms=50,
            world="demo",
            place="kitchen",
            heading_deg=START_DEG,
            pose_file=str(pose),
        )
    )
    stack = Stack(tmp_path)
    try:
        path = emu.start_pty()
        db = tmp_path / "places.sqlite"
        endpoint = stack.worker(db, free_port(), insecure=True)
        cfg = stack.robotd_config(
            "robotd",
            f"arcos://{path}?baud=9600",
            f"sim://?pose_file={pose}",
            endpoint,
            insecure=True,
            sweep={"settle_s": 0.0},
        )
        yield Rig(stack, emu, cfg, db)
    finally:
        stack.close()
        emu.stop()


LEARN = {"cmd": "sweep", "place": "kitchen", "visit": "A", "frames": FRAMES, "step_deg": STEP_DEG}
LOCALISE = {"cmd": "sweep", "full": True, "frames": FRAMES, "step_deg": STEP_DEG}


def _killed_at(rig: Rig, frames_sent: int, req: dict[str, Any], taught: bool = False) -> int:
    """robotd started (with `taught`, kitchen/A learnt first), the sweep `req` queued, and
    robotd SIGKILLed once it has sent `frames_sent` frames; returns the job's id. The robot
    is left still."""
    sock = rig.stack.robotd(rig.config)
    if taught:
        learnt = wait_job(sock, request(sock, LEARN)["job"]["id"], 60.0)
        assert "succeeded" == learnt["state"], learnt
    job = request(sock, req)["job"]

    def sent() -> int:
        progress = request(sock, {"cmd": "job", "id": job["id"]})["job"]["progress"]
        return int(progress.get("frames_sent", 0))

    wait_for(lambda: sent() >= frames_sent, 60.0, f"{frames_sent} frames sent")
    rig.stack.kill("robotd")
    # the pty hung up: the robot's session ends, and the robot stops where it is
    wait_for(lambda: not rig.emu.true_pose().moving, 10.0, "the robot still")
    return int(job["id"])


def _stored_headings(db: Path) -> list[float]:
    """The headings the worker stored kitchen/A's frames at, in the order of the turn."""
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as conn:
        rows = conn.execute(
            "SELECT s.heading_deg FROM sets s JOIN visits v ON s.visit_id = v.id"
            " JOIN places p ON v.place_id = p.id WHERE p.name = 'kitchen' AND v.name = 'A'"
            " ORDER BY s.heading_deg"
        ).fetchall()
    conn.close()
    return [float(h) for (h,) in rows]


def _off_deg(stored: list[float], true: list[float]) -> list[float]:
    """Each stored heading's error against the true turn from the first frame (deg)."""
    return [
        round(abs(wrap_deg(s - wrap_deg(t - true[0]))), 1)
        for s, t in zip(stored, true, strict=False)
    ]


def test_a_learn_resumed_after_the_robot_was_power_cycled_starts_again_at_true_headings(
    rig: Rig,
) -> None:
    """robotd killed at frame 3 of 8, the robot power-cycled (odometry back at 0, 60 deg
    short of frame 2's): the sweep starts again from its first frame, saying why, and every
    frame is stored at its true heading from the first."""
    job_id = _killed_at(rig, 3, LEARN)
    rig.emu.power_cycle()
    with rig.emu._lock:
        rig.emu.turned_from.clear()  # the restarted sweep's turns only
    sock = rig.stack.robotd(rig.config)
    done = wait_job(sock, job_id, 90.0)
    wait_for(lambda: not rig.emu.true_pose().moving, 10.0, "the robot still")
    # frame k's true heading: where the turn to frame k + 1 began, the last where it ended
    true = [*rig.emu.turned_from, rig.emu.true_pose().heading_deg]
    r = done["result"]
    assert ("succeeded", FRAMES, 1, f"{done['params']['sweep_id']}-1") == (
        done["state"],
        r["frames"],
        r.get("odometry_restarts"),
        r["sweep_id"],
    ), done
    # the frame the kill came after: the job row may lag what was sent by a frame
    said = (
        r"the robot's odometry does not continue the spooled frames \(power-cycled, or moved"
        r" by hand\?\): it reads x 0 mm, y 0 mm, heading 0\.0 deg; frame [2-7] was taken at"
        r" x 0 mm, y 0 mm, heading \d+\.\d deg, the next at heading \d+\.\d deg"
    )
    assert re.fullmatch(said, r["odometry_restarted"]), r
    assert "sweep_odometry_jump" in rig.stack.log_text("robotd")
    assert [0.0] * FRAMES == _off_deg(_stored_headings(rig.db), true)


def test_a_learn_resumed_with_the_robot_left_alone_resumes_from_its_spooled_frames(
    rig: Rig,
) -> None:
    """robotd killed at frame 3 of 8, the robot not power-cycled: the sweep resumes under
    its own id from its spooled frames, and the frames end where the robot truly turned."""
    job_id = _killed_at(rig, 3, LEARN)
    sock = rig.stack.robotd(rig.config)
    done = wait_job(sock, job_id, 90.0)
    wait_for(lambda: not rig.emu.true_pose().moving, 10.0, "the robot still")
    r = done["result"]
    stored = _stored_headings(rig.db)
    turned = wrap_deg(rig.emu.true_pose().heading_deg - START_DEG) % 360.0
    assert ("succeeded", True, None, done["params"]["sweep_id"]) == (
        done["state"],
        r["resumed"],
        r.get("odometry_restarts"),
        r["sweep_id"],
    ), done
    assert [STEP_DEG * k for k in range(FRAMES)] == [round(h) for h in stored]
    assert round(stored[-1]) == round(turned)


def test_a_localise_resumed_after_the_robot_was_power_cycled_starts_again(rig: Rig) -> None:
    """A localise of the whole turn killed at frame 3 of 8, the robot power-cycled: its
    decision is made from the 8 frames of a sweep started again, none of the old one's."""
    job_id = _killed_at(rig, 3, LOCALISE, taught=True)
    rig.emu.power_cycle()
    sock = rig.stack.robotd(rig.config)
    done = wait_job(sock, job_id, 90.0)
    r = done["result"]
    assert ("succeeded", 1, f"{done['params']['sweep_id']}-1", FRAMES) == (
        done["state"],
        r.get("odometry_restarts"),
        r["sweep_id"],
        r["decision"].get("frame_count"),
    ), done


@pytest.mark.parametrize(
    ("now", "continues"),
    [
        ((0.0, 0.0, 60.0), True),  # where the frame was taken
        ((1.0, -2.0, 75.0), True),  # on the turn to the next frame
        ((0.0, 0.0, 93.0), True),  # the next frame's, overshot by less than the slack
        ((0.0, 0.0, 97.0), False),  # past the next frame
        ((0.0, 0.0, 55.0), False),  # back before the frame
        ((60.0, 0.0, 60.0), False),  # moved
        ((0.0, 0.0, 0.0), False),  # a booted controller
    ],
)
def test_the_odometry_carries_on_from_a_frame_only_on_its_turn_to_the_next(
    now: tuple[float, float, float], continues: bool
) -> None:
    """Frame 2 at 60 deg, the next at 90 deg, tolerance 1.5 deg: the robot may stand there,
    or on the turn between (plus 3.5 deg), not elsewhere, moved, or reading (0, 0, 0)."""
    gap = odometry_gap(now, (0.0, 0.0, 60.0), 60.0, 90.0, 1.5, "frame 2")
    assert continues == (gap is None), gap


@pytest.mark.parametrize(("last_deg", "continues"), [(0.0, True), (1.0, False)])
def test_a_zero_reading_is_a_jump_only_where_the_frame_was_not_at_zero(
    last_deg: float, continues: bool
) -> None:
    """A robot reading (0, 0, 0) whose frame was taken there carries on; one whose frame
    was at 1 deg, within the turn's tolerance of it, has booted again."""
    last = (0.0, 0.0, last_deg)
    gap = odometry_gap((0.0, 0.0, 0.0), last, last_deg, 30.0, 1.5, "frame 0")
    assert continues == (gap is None), gap


def test_robotctl_says_why_a_resumed_sweep_starts_again() -> None:
    """robotctl's line for an odometry restart gives its reason, not 'the base link is back'
    (the line a link restart gets)."""
    from robotd.progress import device_line

    line = device_line(
        7,
        {"event": "sweep_odometry_restarted", "reason": "the robot's odometry does not continue"},
    )
    assert line == (
        "[yellow]job 7: the sweep starts again from its first frame[/]"
        " (the robot's odometry does not continue)"
    )


def test_status_and_jobs_say_a_sweep_started_again_for_its_odometry() -> None:
    """`robotctl status`/`jobs`/`job` mark a job whose resumed sweep started again because
    the odometry did not carry on, as they mark one restarted for its base link."""
    from robotd.status_view import resumed

    job = {"state": "succeeded", "interruptions": 1, "progress": {"odometry_restarts": 1}}
    assert "resumed, restarted: the odometry did not continue (power cycle?)" == resumed(job)
