"""`robotctl wait ID` on a real robotd: a job queued with --no-wait followed to its end, an
ended job shown at once, and a job followed through robotd stopping and through robotd
killed, to the resumed job's end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from robotd.stack import Stack, free_port, request, wait_for
from tests.robotd.conftest import ROOT, robotctl
from tests.robotd.test_robotctl import _in_the_office, _lines, _next_event

pytestmark = pytest.mark.timeout(120)


def _turning(stack: Stack, speed: int, **sections: Any) -> Path:
    """robotd's config: the sim base turning at `speed`, no worker, `sections` besides."""
    return stack.robotd_config(
        "robotd",
        f"sim://?speed={speed}",
        "sim://?robot=sim",
        "tcp://127.0.0.1:1",
        insecure=True,
        **sections,
    )


def _wait(sock: Path, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "robotd.robotctl", "wait", *args, "--socket", str(sock)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )


def _waiting_on_a_turn(stack: Stack, cfg: Path, *wait_args: str) -> tuple[Path, Any]:
    """robotd started with `cfg`, a `rotate 300` queued and turning, and `robotctl wait 1
    WAIT_ARGS` following it (1 s in, of the 3 s turn): robotd's socket and robotctl."""
    sock = stack.robotd(cfg)
    robotctl("rotate", "300", "--no-wait", "--socket", str(sock))
    wait_for(lambda: request(sock, {"cmd": "status"})["base"]["moving"], 30.0, "the turn", 0.02)
    proc = _wait(sock, "1", *wait_args)
    time.sleep(1.0)  # robotctl is up and follows the turn
    return sock, proc


def _restarted_under_a_turn(tmp_path: Path, how: str, **sections: Any) -> tuple[int, str, str]:
    """robotd stopped ("stop", SIGTERM) or killed ("kill") under a turn `robotctl wait`
    follows, then started again with `sections` in its config: wait's exit code, what it
    said (stdout and stderr, whitespace collapsed) and `robotctl jobs`' table after."""
    stack = Stack(tmp_path)
    proc = None
    try:
        _, proc = _waiting_on_a_turn(stack, _turning(stack, 1))
        if how == "stop":
            stack.stop("robotd")
        else:
            stack.kill("robotd")
        sock = stack.robotd(_turning(stack, 1, **sections))
        out, err = proc.communicate(timeout=60)
        # wide: the table's columns are not what this reads (its `when` wraps at 80)
        wide = {**os.environ, "COLUMNS": "200"}
        jobs = robotctl("jobs", "--socket", str(sock), env=wide).stdout
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
        stack.close()
    return proc.returncode, " ".join((out + err).split()), jobs


def test_wait_follows_a_queued_job_and_shows_an_ended_one_at_once(tmp_path: Path) -> None:
    """`rotate --no-wait`, then `wait 1`: the turn's answer, exit 0; `wait 1` again once it
    has ended says the same at once; an unknown job is refused by id (exit 1)."""
    stack = Stack(tmp_path)
    try:
        sock = stack.robotd(_turning(stack, 8))
        robotctl("rotate", "90", "--no-wait", "--socket", str(sock))
        first = robotctl("wait", "1", "--socket", str(sock))
        again = robotctl("wait", "1", "--socket", str(sock))
        unknown = robotctl("wait", "9", "--socket", str(sock))
    finally:
        stack.close()
    assert (0, True, 0, first.stdout, 1, "robotctl: no job with id 9") == (
        first.returncode,
        first.stdout.startswith("turned 90.0 deg"),
        again.returncode,
        again.stdout,
        unknown.returncode,
        unknown.stderr.strip(),
    ), first.stdout + first.stderr + again.stderr


def test_wait_on_a_queued_job_says_what_it_waits_behind(tmp_path: Path) -> None:
    """A turn queued behind a running one: wait says so first, then the turn's answer."""
    stack = Stack(tmp_path)
    try:
        sock = stack.robotd(_turning(stack, 1))
        robotctl("rotate", "360", "--no-wait", "--socket", str(sock))  # 3.6 s: wait comes first
        robotctl("rotate", "90", "--no-wait", "--socket", str(sock))
        r = robotctl("wait", "2", "--socket", str(sock))
    finally:
        stack.close()
    assert (0, "job 2 is queued behind job 1 (rotate)", True) == (
        r.returncode,
        r.stdout.splitlines()[0],
        "turned 90.0 deg" in r.stdout,
    ), r.stdout + r.stderr


def test_wait_for_a_robotd_that_never_comes_exits_3_at_its_timeout(tmp_path: Path) -> None:
    """No robotd on the socket: wait says once that it waits for robotd, and exits 3 at
    its --timeout saying robotd did not come up; `status` still exits 3 at once."""
    sock = tmp_path / "none.sock"
    t0 = time.monotonic()
    r = robotctl("wait", "1", "--timeout", "1.5", "--socket", str(sock))
    took_s = time.monotonic() - t0
    status = robotctl("status", "--socket", str(sock))
    away = (
        f"robotd is not listening on {sock}: No such file or directory (is it running?"
        " `systemctl status robotd` and `journalctl -u robotd -n 20` say why not)"
    )
    assert (
        3,
        f"robotctl: {away}; waiting up to 1.5 s for robotd to come up and follow job 1 (Ctrl-C"
        " stops waiting, not the job)",
        f"robotctl: robotd did not come up within --timeout (1.5 s): {away}",
        True,
        (3, f"robotctl: {away}"),
    ) == (
        r.returncode,
        r.stdout.strip(),
        r.stderr.strip(),
        1.5 <= took_s < 10,
        (status.returncode, status.stderr.strip()),
    ), r.stdout + r.stderr


def test_wait_started_while_robotd_restarts_follows_the_resumed_job(tmp_path: Path) -> None:
    """`robotctl rotate` exits 7 as robotd stops ("robotctl wait 1 follows it then"); a
    `wait 1` started while robotd is down says so once, waits for it, and follows the
    resumed turn to its end: exit 0 (it exited 3 at once)."""
    stack = Stack(tmp_path)
    proc = None
    try:
        sock = stack.robotd(_turning(stack, 1))
        rotate = subprocess.Popen(
            [sys.executable, "-m", "robotd.robotctl", "rotate", "300", "--socket", str(sock)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )
        wait_for(lambda: request(sock, {"cmd": "status"})["base"]["moving"], 30.0, "the turn", 0.02)
        time.sleep(1.0)  # robotctl has its reply and follows the turn
        stack.stop("robotd")
        rotated = rotate.communicate(timeout=30)[0]
        proc = _wait(sock, "1", "--timeout", "60")
        time.sleep(1.5)  # wait is up and knocking on the socket of nobody
        stack.robotd(_turning(stack, 1))
        out, err = proc.communicate(timeout=60)
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
        stack.close()
    said = " ".join(out.split())
    assert (7, True, 0, 1, True) == (
        rotate.returncode,
        "robotctl wait 1 follows it then" in " ".join(rotated.split()),
        proc.returncode,
        said.count("waiting up to 60 s for robotd to come up and follow job 1"),
        "turned " in said,
    ), out + err


def test_wait_follows_a_turn_through_a_robotd_restart(tmp_path: Path) -> None:
    """SIGTERM to robotd under a `rotate 300` that `wait` follows, then robotd started
    again: wait says it waits, follows the resumed turn and exits 0 with its answer, and
    `robotctl jobs` marks the job resumed."""
    rc, said, jobs = _restarted_under_a_turn(tmp_path, "stop")
    assert (0, True, True, True) == (
        rc,
        "job 1 interrupted: signal SIGTERM; robotd is stopping, and the job resumes with the"
        " rest of its turn when robotd starts again (robotctl waits for it)" in said,
        "turned 300.0 deg" in said,
        "succeeded (resumed)" in jobs,
    ), said + jobs


def test_wait_follows_a_sweep_through_robotd_killed(tmp_path: Path) -> None:
    """`wait --json` on a learn; robotd SIGKILLed a few frames in and started again: wait
    says robotd went away, follows the sweep robotd resumes from its spool, and exits 0
    with the finished job, all its frames taken, marked resumed."""
    stack, port = Stack(tmp_path), free_port()
    cfg = _in_the_office(stack, port, settle_s=0.4)  # 0.5 s a frame: time to kill
    proc = None
    try:
        stack.worker(stack.root / "empty.sqlite", port, insecure=True)
        sock = stack.robotd(cfg)
        cmd = ["sweep", "--learn", "office", "--visit", "W", "--frames", "10", "--no-wait"]
        robotctl(*cmd, "--socket", str(sock))
        proc = _wait(sock, "1", "--json")
        lines = _lines(proc)
        time.sleep(1.0)  # robotctl is up and follows the job

        def sent() -> int:
            return int(
                request(sock, {"cmd": "job", "id": 1})["job"]["progress"].get("frames_sent", 0)
            )

        wait_for(lambda: sent() >= 3, 30.0, "three frames", 0.02)
        stack.kill("robotd")
        away = _next_event(lines, "robotd_away", 30.0)
        stack.robotd(cfg)
        finished: dict[str, Any] = _next_event(lines, "job_finished", 90.0)["job"]
        rc = proc.wait(30)
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
        stack.close()
    assert (0, 1, "succeeded", 10, True, 1) == (
        rc,
        away["job_id"],
        finished["state"],
        finished["result"]["frames"],
        finished["result"]["resumed"],
        finished["interruptions"],
    ), json.dumps(finished)


def test_wait_reports_a_turn_failed_at_restart_by_on_interrupted_fail(tmp_path: Path) -> None:
    """robotd SIGKILLed under a turn `wait` follows, started again with jobs.on_interrupted
    = fail: wait exits 1 with the failure, and `robotctl jobs` says the job was interrupted,
    not resumed (nothing resumed it)."""
    rc, said, jobs = _restarted_under_a_turn(tmp_path, "kill", jobs={"on_interrupted": "fail"})
    assert (1, True, True) == (
        rc,
        "job 1 failed: interrupted by a crash or reboot mid-turn (jobs.on_interrupted = fail)"
        in said,
        "failed (interrupted)" in jobs,
    ), said + jobs


def test_wait_for_a_robotd_stopped_for_good_ends_at_its_timeout(tmp_path: Path) -> None:
    """robotd stopped under a turn `wait --timeout 4` follows, and not started again: wait
    exits 3 at its timeout, naming the job and the command that follows it later."""
    stack = Stack(tmp_path)
    proc = None
    try:
        _, proc = _waiting_on_a_turn(stack, _turning(stack, 1), "--timeout", "4")
        stack.stop("robotd")
        out, err = proc.communicate(timeout=30)
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
        stack.close()
    assert (3, True) == (
        proc.returncode,
        err.endswith(
            "robotctl: robotd did not come back within the timeout; job 1 resumes at its next"
            " start (robotctl wait 1 follows it then)\n"
        ),
    ), out + err


def test_wait_started_during_the_link_check_says_the_wait_once(tmp_path: Path) -> None:
    """`wait` started while robotd checks why the worker did not answer (up to 2 s, status
    `checking`) says the job waits once, with the check's reasons, not once without them
    and again with them."""
    from tests.robotd.test_robotctl import _no_worker

    stack = Stack(tmp_path)
    try:
        sock = stack.robotd(_no_worker(stack, retry_after_s=60.0))
        robotctl("sweep", "--no-wait", "--socket", str(sock))
        wait_for(
            lambda: (request(sock, {"cmd": "status"}).get("waiting") or {}).get("checking"),
            30.0,
            "the link check",
            0.02,
        )
        proc = _wait(sock, "1", "--timeout", "4")
        out, err = proc.communicate(timeout=30)
    finally:
        stack.close()
    said = out.count("job 1 waiting for the offload worker")
    assert (5, 1, True) == (proc.returncode, said, "unavailable" in out), out + err
