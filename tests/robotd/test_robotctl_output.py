"""robotctl's output as a lab's script meets it, on a real robotd: a reader that goes away
(`robotctl sweep --full | head -1`) is exit 141, text or --json, for every command, and the
job goes on; a stdout closed from the start (`>&-`) is exit 2 before robotd is asked
anything; a usage error with --json is a JSON object too."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from robotd.stack import Stack, request, wait_job

pytestmark = pytest.mark.timeout(240)
ROOT = Path(__file__).resolve().parents[2]
ROBOTCTL = [sys.executable, "-m", "robotd.robotctl"]


def _bash(script: str, sock: Path) -> subprocess.CompletedProcess[str]:
    """`script` in bash, robotctl on its PATH and on robotd's socket, as a lab types it."""
    env = {**os.environ, "ROBOTD_CONTROL_SOCKET": str(sock)}
    env["PATH"] = f"{ROOT / '.venv' / 'bin'}:{env['PATH']}"
    return subprocess.run(
        ["bash", "-c", script], capture_output=True, text=True, timeout=120, cwd=ROOT, env=env
    )


@pytest.fixture(scope="module")
def turning(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A real robotd on the sim base (quick turns, no worker) that has turned once (job 1):
    its control socket."""
    stack = Stack(tmp_path_factory.mktemp("turning"))
    cfg = stack.robotd_config(
        "robotd", "sim://?speed=8", "sim://?robot=sim", "tcp://127.0.0.1:1", insecure=True
    )
    try:
        sock = stack.robotd(cfg)
        job = request(sock, {"cmd": "rotate", "angle_deg": 10.0})["job"]
        wait_job(sock, job["id"], 30.0)
        yield sock
    finally:
        stack.close()


def _unread(argv: list[str], sock: Path) -> subprocess.CompletedProcess[str]:
    """robotctl `argv` with its stdout a pipe whose reader has gone before it writes."""
    read, write = os.pipe()
    os.close(read)
    try:
        return subprocess.run(
            [*ROBOTCTL, *argv, "--socket", str(sock)],
            stdout=write,
            stderr=subprocess.PIPE,
            text=True,
            timeout=60,
            cwd=ROOT,
        )
    finally:
        os.close(write)


@pytest.mark.parametrize("json_flag", [[], ["--json"]], ids=["text", "json"])
@pytest.mark.parametrize(
    "argv",
    [["status"], ["jobs"], ["job", "1"], ["logs"], ["wait", "1"], ["rotate", "5"], ["stop"]],
    ids=lambda a: a[0],
)
def test_every_command_exits_141_when_its_reader_is_gone(
    argv: list[str], json_flag: list[str], turning: Path
) -> None:
    """Each command's output to a pipe nobody reads: exit 141, text (rich's console exited
    1 there) or --json, without a traceback."""
    r = _unread([*argv, *json_flag], turning)
    assert (141, False) == (r.returncode, "Traceback" in r.stderr), r.stderr


@pytest.mark.parametrize("json_flag", ["", "--json "], ids=["text", "json"])
def test_a_sweep_piped_to_head_exits_141_and_the_sweep_goes_on(
    json_flag: str, stack: Stack, taught: tuple[Stack, str]
) -> None:
    """docs/robotd.md's example, `robotctl sweep --full | head -1`: the first frame's line,
    then exit 141 saying robotd goes on with the job, which turns on to its end."""
    cfg = stack.robotd_config(
        "robotd",
        "sim://?world=demo&place=kitchen&x=0.3&speed=4",
        "sim://?robot=sim",
        taught[1],
        sweep={"settle_s": 0.0},
    )
    sock = stack.robotd(cfg)
    r = _bash(f'robotctl {json_flag}sweep --full | head -1; echo "rc=${{PIPESTATUS[0]}}"', sock)
    running = request(sock, {"cmd": "job", "id": 1})["job"]["state"]
    ended = wait_job(sock, 1, 120.0)
    said = (
        "robotctl: output closed: stopped following job 1; robotd goes on with it (robotctl"
        " cancel 1 stops it, robotctl wait 1 follows it again)"
    )
    first = r.stdout.splitlines()[0]
    assert (True, "rc=141", said, "running", "succeeded", 36) == (
        first.startswith('{"event": "decision"') if json_flag else first.startswith("job 1 "),
        r.stdout.splitlines()[-1],
        r.stderr.strip(),
        running,
        ended["state"],
        ended["result"]["frames"],
    ), r.stdout + r.stderr


@pytest.mark.parametrize("command", ["status", "sweep --full", "--json status"])
def test_a_stdout_closed_from_the_start_asks_robotd_nothing(command: str, turning: Path) -> None:
    """`robotctl sweep --full >&-`: exit 2 with one line saying stdout is closed and how to
    discard the answer, no traceback, and no job queued (the robot does not move)."""
    before = request(turning, {"cmd": "jobs"})["jobs"]
    r = _bash(f"robotctl {command} >&-", turning)
    after = request(turning, {"cmd": "jobs"})["jobs"]
    want = (
        "robotctl: stdout is closed (>&-), where robotctl says its answer: nothing was asked"
        " of robotd; to discard the answer, send it to /dev/null (> /dev/null)"
    )
    assert (2, want, before) == (r.returncode, r.stderr.strip(), after)


@pytest.mark.parametrize(
    ("argv", "error"),
    [
        (
            ["--json", "sweep", "--timeout", "0"],
            "robotctl sweep: argument --timeout: must be a number of seconds above 0, got 0",
        ),
        (
            ["rotate", "ninety", "--json"],
            "robotctl rotate: argument deg: invalid float value: 'ninety'",
        ),
        (["--json"], "robotctl: the following arguments are required: COMMAND"),
        (["--json", "sweep", "--learn", ""], "--learn needs a name, got an empty one"),
    ],
    ids=["timeout", "deg", "no-command", "empty-name"],
)
def test_a_usage_error_with_json_is_a_json_error_too(
    argv: list[str], error: str, turning: Path
) -> None:
    """A usage error with --json: exit 2, the plain text on stderr as without it, and a JSON
    error object (code "usage") on stdout, where it printed nothing; nothing is queued."""
    before = request(turning, {"cmd": "jobs"})["jobs"]
    r = subprocess.run(
        [*ROBOTCTL, *argv, "--socket", str(turning)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    reply: Any = json.loads(r.stdout)
    after = request(turning, {"cmd": "jobs"})["jobs"]
    assert (2, {"ok": False, "code": "usage", "error": error}, True, before) == (
        r.returncode,
        reply,
        error.split(": ", 1)[-1] in r.stderr,
        after,
    ), r.stdout + r.stderr
