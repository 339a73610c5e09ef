"""Whole processes over real bytes: the emulator's command line, and SIGTERM in a driver."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

from hal.arcos import Cmd
from hal.base import open_base, wait_until

PY = sys.executable


def test_emulator_cli_prints_pty_and_serves(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """`python -m hal.arcos_emulator --pty` prints a path a driver can connect to and turn."""
    proc = subprocess.Popen(
        [PY, "-m", "hal.arcos_emulator", "--pty", "--rot-vel-max", "300", "--rot-accel", "1000"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        path = proc.stdout.readline().strip()  # type: ignore[union-attr]
        with open_base(f"arcos://{path}?baud=9600") as base:
            base.connect(timeout_s=10)
            st = base.rotate_by(10, timeout_s=5)
        assert 10.0 == round(st.pose.heading_deg)
    finally:
        proc.terminate()
        proc.wait(5)


def test_sigterm_stops_motors_and_closes(make_emulator) -> None:  # type: ignore[no-untyped-def]
    """SIGTERM to a driver process makes it send ENABLE 0 and CLOSE before it exits."""
    emu = make_emulator()
    host, port = emu.start_tcp()
    script = textwrap.dedent(f"""
        import sys, time
        import structlog
        structlog.configure(logger_factory=structlog.PrintLoggerFactory(sys.stderr))
        from hal.base.arcos import install_signal_handlers, shutdown_requested
        from hal.base import open_base
        install_signal_handlers()
        base = open_base("arcos+tcp://{host}:{port}")
        base.connect(timeout_s=10)
        print("connected", flush=True)
        while not shutdown_requested():
            time.sleep(0.05)
        time.sleep(0.5)  # the I/O thread does the goodbye
        sys.exit(0)
    """)
    proc = subprocess.Popen([PY, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert "connected" == proc.stdout.readline().strip()  # type: ignore[union-attr]
        time.sleep(0.2)
        os.kill(proc.pid, signal.SIGTERM)
        proc.wait(5)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert wait_until(lambda: emu.session == "wait", 2.0)
    tail = [c for _, c, _ in emu.command_log() if c != Cmd.PULSE][-3:]
    assert [Cmd.STOP, Cmd.ENABLE, Cmd.CLOSE] == tail


def test_exit_without_close_still_says_goodbye(make_emulator) -> None:  # type: ignore[no-untyped-def]
    """A program that ends without close() still disables the motors (atexit)."""
    emu = make_emulator()
    host, port = emu.start_tcp()
    script = f"""
from hal.base import open_base
base = open_base("arcos+tcp://{host}:{port}")
base.connect(timeout_s=10)
"""
    subprocess.run([PY, "-c", script], timeout=20, check=True)
    time.sleep(0.2)
    assert [0] == emu.received(Cmd.ENABLE)[-1:]


def _emulator(*args: str) -> subprocess.CompletedProcess[str]:
    """`python -m hal.arcos_emulator ARGS` expected to end by itself (bounded)."""
    return subprocess.run(
        [PY, "-m", "hal.arcos_emulator", *args], capture_output=True, text=True, timeout=30
    )


def test_emulator_on_a_port_in_use_says_so_without_a_traceback() -> None:
    """--tcp on a port another program holds exits 1 with one line naming the address,
    not OSError's traceback."""
    import socket

    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        run = _emulator("--tcp", f"127.0.0.1:{port}")
    said = f"emulator: cannot serve on 127.0.0.1:{port}: Address already in use (is another"
    assert (1, "", True, 1) == (
        run.returncode, run.stdout, run.stderr.startswith(said), len(run.stderr.splitlines())
    )  # fmt: skip


def test_emulator_port_beyond_65535_is_a_usage_error() -> None:
    """--tcp HOST:99999 is refused by the argument parser (exit 2), not bind()'s
    OverflowError traceback."""
    run = _emulator("--tcp", "127.0.0.1:99999")
    assert (2, True) == (run.returncode, "a port 0-65535" in run.stderr.splitlines()[-1])


def test_emulator_pose_file_that_cannot_be_written_is_refused_at_start(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """--pose-file under a file exits 1 naming it before serving, where the serving
    thread died at the client's OPEN and the driver was told the link went quiet."""
    (tmp_path / "f").write_text("")
    run = _emulator("--pty", "--pose-file", str(tmp_path / "f" / "pose.json"))
    said = f"emulator: cannot write the pose file {tmp_path / 'f' / 'pose.json'}: Not a directory"
    assert (1, "", said) == (run.returncode, run.stdout, run.stderr.strip())


def test_emulator_publishes_its_pose_before_any_client(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The pose file holds where the robot stands as soon as the emulator prints its
    address, so a sim camera opened before the driver connects finds it."""
    pose = tmp_path / "pose.json"
    proc = subprocess.Popen(
        [PY, "-m", "hal.arcos_emulator", "--pty", "--place", "kitchen", "--pose-file", str(pose)],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        proc.stdout.readline()  # type: ignore[union-attr]
        assert (True, "kitchen") == (pose.is_file(), json.loads(pose.read_text())["place"])
    finally:
        proc.terminate()
        proc.wait(5)
