"""`python -m hal check`: the bring-up tool against the emulator, a video file and errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hal", "check", *args], capture_output=True,
                          text=True, timeout=60)  # fmt: skip


def _video(path: Path) -> Path:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (64, 48))
    for _ in range(5):
        w.write(np.full((48, 64, 3), 99, np.uint8))
    w.release()
    return path


def test_check_reports_emulator_and_saves_frame(make_emulator, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """Against the emulator over TCP with a video camera: JSON report, turns, frame saved."""
    emu = make_emulator(firmware="EMU-9")
    host, port = emu.start_tcp()
    out = tmp_path / "frame.jpg"
    video = _video(tmp_path / "v.avi")
    res = _run("--base", f"arcos+tcp://{host}:{port}", "--camera", f"file://{video}",
               "--out", str(out), "--json")  # fmt: skip
    rep = json.loads(res.stdout)
    got = (rep["ok"], rep["base"]["firmware"], [t["commanded_deg"] for t in rep["turns"]],
           cv2.imread(str(out)).shape)  # fmt: skip
    assert (True, "EMU-9", [10.0, -10.0], (48, 64, 3)) == got


def test_check_text_output_names_robot(make_emulator) -> None:  # type: ignore[no-untyped-def]
    """The human output names the robot's class and subclass."""
    emu = make_emulator()
    res = _run("--base", f"arcos://{emu.start_pty()}?baud=9600")
    assert "emulator / Pioneer / p2dx" in res.stdout


def test_check_failure_exit_status_and_step() -> None:
    """A missing port fails with exit status 1 and names the step that failed."""
    res = _run("--base", "arcos:///dev/nonexistent-tty", "--timeout", "2")
    assert (1, True) == (res.returncode, "FAILED at 'connect base'" in res.stderr)


def test_a_bad_camera_is_found_before_the_robot_moves(tmp_path: Path) -> None:
    """A camera URL its backend refuses, or a video file that does not exist, fails the
    check before any turn, saying what is wrong."""
    got = []
    for camera, _step, words in (
        ("bogus://x", "camera URL", "unknown camera URL scheme 'bogus'"),
        (
            "v4l2:///dev/video0?width=abc",
            "camera URL",
            "option width in 'v4l2:///dev/video0?width=abc' must be a whole number, got 'abc'",
        ),
        (f"file://{tmp_path}/nonexist.avi", "open camera", "nonexist.avi does not exist"),
        # opens, but gives no frame: its pose file is not there
        (f"sim://?pose_file={tmp_path}/pose.json", "first frame", "cannot read the sim pose"),
    ):
        res = _run("--base", "sim://?speed=8", "--camera", camera, "--json")
        rep = json.loads(res.stdout)
        got.append((res.returncode, rep["error"]["step"], words in rep["error"]["message"],
                    "turns" in rep))  # fmt: skip
    assert [(1, "camera URL", True, False), (1, "camera URL", True, False),
            (1, "open camera", True, False), (1, "first frame", True, False)] == got  # fmt: skip


def test_a_device_that_is_no_camera_fails_with_our_line_alone() -> None:
    """`--camera v4l2:///dev/null`: stderr is our FAILED line naming the device, without
    OpenCV's `[ WARN:0@...]` lines above it."""
    res = _run("--base", "sim://?speed=8", "--camera", "v4l2:///dev/null")
    want = (
        "FAILED at 'open camera': /dev/null exists but OpenCV cannot open it"
        " (busy in another program, or not a capture device)\n"
    )
    assert (1, want) == (res.returncode, res.stderr)


def test_bad_timeout_is_a_usage_error() -> None:
    """--timeout 0 is refused by the argument parser (status 2), before anything connects."""
    res = _run("--base", "sim://?speed=8", "--timeout", "0", "--json")
    assert (2, True) == (res.returncode, "--timeout: must be > 0" in res.stderr)


def test_unwritable_out_fails_before_the_turn(tmp_path: Path) -> None:
    """An --out extension OpenCV cannot write fails at its own step before any turn."""
    res = _run("--base", "sim://?speed=8", "--camera", "sim://?robot=sim",
               "--out", str(tmp_path / "x.xyz"), "--json")  # fmt: skip
    rep = json.loads(res.stdout)
    assert (1, f"save {tmp_path / 'x.xyz'}", False) == (
        res.returncode, rep["error"]["step"], "turns" in rep)  # fmt: skip


def test_a_check_without_a_camera_says_it_checked_the_base_only() -> None:
    res = _run("--base", "sim://?speed=8")
    assert (0, "all checks passed (the base only: no --camera given)") == (
        res.returncode,
        res.stdout.splitlines()[-1],
    )


def test_the_emulator_refuses_a_place_its_world_lacks_at_its_start() -> None:
    """`--place kitchn` is a usage error naming the world's places, before it serves."""
    res = subprocess.run(
        [sys.executable, "-m", "hal.arcos_emulator", "--tcp", "127.0.0.1:0", "--place", "kitchn"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert (2, "", True) == (
        res.returncode,
        res.stdout,
        "has no place 'kitchn'; known: bedroom, hallway, kitchen" in res.stderr,
    )
