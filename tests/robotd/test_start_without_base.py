"""robotd started with its robot absent or switched off, for real: robotd as a process whose
arcos:// URL names a pty path that does not exist yet (a USB-serial adapter not plugged
in) or a pty nobody answers on (the robot off), the ARCOS emulator on a pty appearing
there later, robotctl as a process. Before, robotd exited 1 after ~1 s or ~7 s, a restart
loop under systemd, and nothing could be queued meanwhile."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from hal.arcos_emulator import ArcosEmulator, EmulatorOptions
from robotd.stack import Stack, free_port, request, wait_for, wait_job
from tests.robotd.conftest import ROOT, robotctl

pytestmark = pytest.mark.timeout(120)


def _config(stack: Stack, port: str, **base: Any) -> Path:
    """robotd's TOML: the ARCOS base on `port` (9600 baud), a worker nobody serves (a
    rotate needs none), a minute's wait for the base at most."""
    return stack.robotd_config(
        "r",
        f"arcos://{port}?baud=9600",
        f"sim://?pose_file={stack.root / 'pose.json'}",
        f"tcp://127.0.0.1:{free_port()}",
        insecure=True,
        base={"link_wait_s": 60.0, **base},
    )


@pytest.fixture
def unplugged(tmp_path: Path) -> Iterator[tuple[Stack, Path, Path]]:
    """robotd up with its port path absent (as /dev/serial/by-id/... before the adapter is
    plugged in). Yields the stack, robotd's control socket and the port path."""
    stack = Stack(tmp_path / "s")
    port = tmp_path / "robot-tty"
    try:
        sock = stack.robotd(_config(stack, str(port)))
        yield stack, sock, port
    finally:
        stack.close()


def test_robotd_listens_without_its_base_and_status_says_why(
    unplugged: tuple[Stack, Path, Path],
) -> None:
    """With no port there, robotd listens, idle, and `robotctl status` says the base is not
    connected and why (no serial port), not that robotd is not listening."""
    _, sock, port = unplugged
    done = robotctl("--socket", str(sock), "status")
    base = request(sock, {"cmd": "status"})["base"]
    line = next(x for x in done.stdout.splitlines() if x.startswith("base: "))
    assert (0, False, "down", True, True) == (
        done.returncode,
        base["connected"],
        base["link"],
        line.startswith(f"base: arcos://{port}?baud=9600 NOT CONNECTED: no serial port"),
        "robotd tries again every 2 s" in line,
    ), done.stdout + done.stderr


def test_a_rotate_queued_before_the_robot_appears_waits_and_then_turns(
    unplugged: tuple[Stack, Path, Path],
) -> None:
    """A rotate queued while the port is absent waits for the base; once the robot appears
    there (the emulator on a pty, linked at the port's path) robotd connects it by itself
    and the rotate turns: succeeded, 90 deg, and status says the base is up."""
    stack, sock, port = unplugged
    job = request(sock, {"cmd": "rotate", "angle_deg": 90.0})["job"]
    # claimed, and waiting for its base: running, the base still not connected
    wait_for(lambda: request(sock, {"cmd": "status"})["state"] == "running", 10.0, "the claim")
    waiting = request(sock, {"cmd": "status"})
    emu = ArcosEmulator(EmulatorOptions(pose_file=str(stack.root / "pose.json")))
    try:
        port.symlink_to(emu.start_pty())  # as udev makes /dev/serial/by-id/... appear
        done = wait_job(sock, job["id"], 40.0)
        base = request(sock, {"cmd": "status"})["base"]
    finally:
        emu.stop()
    assert (False, "succeeded", True, True) == (
        waiting["base"]["connected"],
        done["state"],
        abs(done["result"]["turned_deg"] - 90.0) < 3.0,
        base["connected"] and base["link"] == "up",
    ), (done, base)


def test_a_stop_ends_a_rotate_waiting_for_the_base(unplugged: tuple[Stack, Path, Path]) -> None:
    """`robotctl stop` while a rotate waits for its base that is not connected ends it,
    cancelled, at once: it does not turn when the robot appears."""
    _, sock, _ = unplugged
    job = request(sock, {"cmd": "rotate", "angle_deg": 90.0})["job"]
    wait_for(lambda: request(sock, {"cmd": "status"})["state"] == "running", 10.0, "the claim")
    done = robotctl("--socket", str(sock), "stop")
    ended = wait_job(sock, job["id"], 5.0)
    assert (0, "cancelled", "stopped by robotctl stop") == (
        done.returncode,
        ended["state"],
        ended["error"],
    ), done.stdout + done.stderr


def test_a_rotate_whose_base_does_not_come_within_link_wait_s_fails_saying_why(
    tmp_path: Path,
) -> None:
    """No robot within base.link_wait_s (1 s): the rotate fails naming why the base is not
    connected and the setting, and robotd goes on listening."""
    stack = Stack(tmp_path / "s")
    port = tmp_path / "robot-tty"
    try:
        sock = stack.robotd(_config(stack, str(port), link_wait_s=1.0))
        job = request(sock, {"cmd": "rotate", "angle_deg": 90.0})["job"]
        done = wait_job(sock, job["id"], 20.0)
        after = request(sock, {"cmd": "status"})
    finally:
        stack.close()
    assert ("failed", True, True, "idle") == (
        done["state"],
        done["error"].startswith(f"base not connected: no serial port {port}"),
        done["error"].endswith("; it did not answer within 1 s (base.link_wait_s)"),
        after["state"],
    ), done


def test_robotd_with_the_robot_switched_off_listens_and_says_so(tmp_path: Path) -> None:
    """A port that is there but silent (a pty nobody answers: the robot off) does not stop
    robotd either: status says no reply to SYNC0, is the robot on?"""
    stack = Stack(tmp_path / "s")
    master, slave = os.openpty()  # held open: the line is there, nothing answers on it
    try:
        sock = stack.robotd(_config(stack, os.ttyname(slave)), timeout_s=40.0)
        base = request(sock, {"cmd": "status"})["base"]
    finally:
        stack.close()
        os.close(slave)
        os.close(master)
    assert (False, True) == (
        base["connected"],
        base["error"].startswith("not connected: no reply to SYNC0 at 9600 baud on")
        and "is the robot on?" in base["error"],
    ), base


def _robotd_exit(config: Path) -> subprocess.CompletedProcess[str]:
    """robotd run to its end with `config`: its exit code and log."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROBOTD_")}
    env.pop("NOTIFY_SOCKET", None)
    return subprocess.run(
        [sys.executable, "-m", "robotd.main", "--config", str(config)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        env=env,
    )


def test_a_port_that_cannot_be_a_serial_device_still_fails_start_up(tmp_path: Path) -> None:
    """A port path that is a plain file is for a human to mend, not to wait out: robotd
    exits 1 at start, naming it, as before."""
    stack = Stack(tmp_path / "s")
    port = tmp_path / "notes.txt"
    port.write_text("not a tty\n")
    done = _robotd_exit(_config(stack, str(port)))
    assert (1, True, False) == (
        done.returncode,
        "robotd_failed" in done.stdout and str(port) in done.stdout,
        (stack.root / "r.sock").exists(),
    ), done.stdout + done.stderr


def test_an_unknown_base_scheme_still_exits_2(tmp_path: Path) -> None:
    """A base URL of no known scheme is a setting to fix: exit 2 naming base.url."""
    stack = Stack(tmp_path / "s")
    cfg = stack.robotd_config(
        "r", "serial:///dev/ttyUSB0", "sim://?robot=sim", "tcp://127.0.0.1:1", insecure=True
    )
    done = _robotd_exit(cfg)
    assert (2, True) == (
        done.returncode,
        done.stderr.startswith("robotd: base.url: unknown base URL scheme 'serial'"),
    ), done.stdout + done.stderr


def test_robotctl_says_where_to_look_when_robotd_is_not_listening(tmp_path: Path) -> None:
    """No robotd on the socket: robotctl exits 3 and names systemctl and journalctl, where
    robotd's own `logs` cannot help (it asks robotd)."""
    sock = tmp_path / "none.sock"
    done = robotctl("--socket", str(sock), "status")
    assert (
        3,
        f"robotctl: robotd is not listening on {sock}: No such file or directory (is it"
        " running? `systemctl status robotd` and `journalctl -u robotd -n 20` say why not)",
    ) == (done.returncode, done.stderr.strip())
