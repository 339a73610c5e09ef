"""The Daemon on the sim base and sim camera, driven by its one-iteration loop; and the
robotd process under a fake systemd notify socket."""

from __future__ import annotations

import os
import signal
import socket
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from robotd.inprocess import InProcess
from robotd.settings import load_settings
from robotd.stack import Stack, free_port

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def rp(tmp_path: Path) -> Any:
    """robotd in-process on the sim base; the worker endpoint has nobody listening."""
    stack = Stack(tmp_path)
    cfg = stack.robotd_config(
        "d",
        "sim://",
        "sim://?robot=sim",
        f"tcp://127.0.0.1:{free_port()}",
        insecure=True,
        worker={"reply_timeout_s": 0.3, "retries": 0},
        jobs={"retry_after_s": 0.0, "max_attempts": 2},
        sweep={"settle_s": 0.0},
    )
    r = InProcess(load_settings(cfg), "sim://?world=demo&place=kitchen&speed=4&heading=37")
    yield r
    r.close()


def test_rotate_job_turns_the_base(rp: Any) -> None:
    """A rotate job of 90 degrees turns the base by about 90 degrees."""
    job = rp.run("rotate", angle_deg=90.0)
    assert ("succeeded", 90) == (job.state, round(job.result["turned_deg"] / 5) * 5)


def test_safety_fault_fails_the_job(rp: Any) -> None:
    """With the e-stop pressed a job fails with a safety-stop reason."""
    rp.daemon.base.inject_fault("estop")
    job = rp.run("rotate", angle_deg=30.0)
    assert ("failed", True) == (job.state, job.error.startswith("safety stop"))


def test_stop_cancels_a_turn_in_progress(rp: Any) -> None:
    """`stop` from another thread ends a running turn at once; the job is cancelled."""
    job = rp.store.enqueue("rotate", {"angle_deg": 300.0})
    t = threading.Thread(target=rp.daemon.run_once)
    t.start()
    while not rp.daemon.base.status().moving:
        time.sleep(0.005)
    reply = rp.daemon.handle({"cmd": "stop"})
    t.join(5.0)
    assert (False, "cancelled", job.id) == (
        t.is_alive(),
        rp.store.get(job.id).state,
        reply["job_id"],
    )


def test_stop_cancels_waiting_jobs(rp: Any) -> None:
    """`stop` also cancels queued jobs, so nothing moves next."""
    job = rp.store.enqueue("rotate", {"angle_deg": 10.0})
    rp.daemon.handle({"cmd": "stop"})
    assert "cancelled" == rp.store.get(job.id).state


def test_unreachable_worker_keeps_the_job_for_a_retry(rp: Any) -> None:
    """A sweep whose worker does not answer goes back to interrupted, frames spooled."""
    job = rp.run("localise")
    assert ("interrupted", True) == (job.state, "worker unavailable" in (job.error or ""))


def test_unreachable_worker_fails_after_max_attempts(rp: Any) -> None:
    """After jobs.max_attempts tries the sweep fails with the reason."""
    job = rp.run("localise")
    assert rp.daemon.run_once()
    got = rp.store.get(job.id)
    assert ("failed", 2) == (got.state, got.attempts)


def test_unknown_command_is_refused(rp: Any) -> None:
    """An unknown control command is a ValueError (a bad_request reply)."""
    with pytest.raises(ValueError, match="unknown command"):
        rp.daemon.handle({"cmd": "dance"})


def test_visit_without_place_is_refused(rp: Any) -> None:
    """`sweep` with a visit but no place is refused."""
    with pytest.raises(ValueError, match="visit needs place"):
        rp.daemon.handle({"cmd": "sweep", "visit": "A"})


def test_stop_on_is_checked_and_kept_with_the_job(rp: Any) -> None:
    """`sweep` may ask a localise to stop on the area; any other value, or asking it of a
    learn, is refused by name."""
    job = rp.daemon.handle({"cmd": "sweep", "stop_on": "area"})["job"]
    assert ("localise", "area") == (job["kind"], job["params"]["stop_on"])
    with pytest.raises(ValueError, match=r"stop_on must be one of \['place', 'area'\], got 'room'"):
        rp.daemon.handle({"cmd": "sweep", "stop_on": "room"})
    with pytest.raises(ValueError, match="stop_on is for localising"):
        rp.daemon.handle({"cmd": "sweep", "place": "kitchen", "stop_on": "area"})


def test_a_coarse_sweep_is_checked_and_kept_with_the_job(rp: Any) -> None:
    """`sweep` may ask a localise to look round coarse first; a step that is no multiple of
    the sweep's, or asking it of a learn, is refused by name when asked, not when run."""
    job = rp.daemon.handle({"cmd": "sweep", "coarse_deg": 30})["job"]
    assert ("localise", 30.0) == (job["kind"], job["params"]["coarse_deg"])
    with pytest.raises(ValueError, match="coarse_deg 25 is not a multiple of the sweep's step 10"):
        rp.daemon.handle({"cmd": "sweep", "coarse_deg": 25})
    with pytest.raises(ValueError, match="coarse_deg is for localising"):
        rp.daemon.handle({"cmd": "sweep", "place": "kitchen", "coarse_deg": 30})


def test_sweep_request_queues_a_learn_job(rp: Any) -> None:
    """`sweep` with a place queues a learn job for that place and visit."""
    job = rp.daemon.handle({"cmd": "sweep", "place": "kitchen", "visit": "B"})["job"]
    assert ("learn", "kitchen", "B") == (
        job["kind"],
        job["params"]["place"],
        job["params"]["visit"],
    )


def _notify_socket(tmp_path: Path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(tmp_path / "notify.sock"))
    s.settimeout(30.0)
    return s


def test_robotd_notifies_systemd_and_stops_cleanly(tmp_path: Path) -> None:
    """robotd sends READY=1 and WATCHDOG=1, and on SIGTERM STOPPING=1 and exits 0."""
    stack = Stack(tmp_path)
    listener = _notify_socket(tmp_path)
    cfg = stack.robotd_config(
        "robotd",
        "sim://?speed=4",
        "sim://?robot=sim",
        f"tcp://127.0.0.1:{free_port()}",
        insecure=True,
    )
    text = cfg.read_text().replace("watchdog_s = 0.0", "") + "watchdog_s = 0.4\n"
    cfg.write_text("watchdog_s = 0.4\n" + text.replace("watchdog_s = 0.4\n", ""))
    stack.env["NOTIFY_SOCKET"] = str(tmp_path / "notify.sock")
    proc = stack.start("robotd", ["-m", "robotd.main", "--config", str(cfg)])
    try:
        seen: list[str] = []
        while "WATCHDOG=1" not in seen or "READY=1" not in seen:
            seen += listener.recv(4096).decode().splitlines()
        proc.send_signal(signal.SIGTERM)
        while "STOPPING=1" not in seen:
            seen += listener.recv(4096).decode().splitlines()
        rc = proc.wait(20)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        listener.close()
    assert (0, True, True) == (
        rc,
        "READY=1" in seen,
        seen.index("READY=1") < seen.index("STOPPING=1"),
    )


def test_shutdown_mid_turn_leaves_the_job_to_resume(rp: Any) -> None:
    """SIGTERM's shutdown() during a turn marks the job interrupted, not failed."""
    job = rp.store.enqueue("rotate", {"angle_deg": 300.0})
    t = threading.Thread(target=rp.daemon.run_once)
    t.start()
    while not rp.daemon.base.status().moving:
        time.sleep(0.005)
    rp.daemon.shutdown("signal SIGTERM")
    t.join(5.0)
    assert "interrupted" == rp.store.get(job.id).state


def test_robotctl_against_a_robotd_process(tmp_path: Path) -> None:
    """robotctl rotate, jobs and logs --json against robotd: the job's summary line in the
    log carries its job id."""
    import json
    import subprocess
    import sys

    stack = Stack(tmp_path)
    cfg = stack.robotd_config(
        "robotd",
        "sim://?speed=4",
        "sim://?robot=sim",
        f"tcp://127.0.0.1:{free_port()}",
        insecure=True,
    )
    try:
        sock = stack.robotd(cfg)

        def ctl(*args: str) -> Any:
            r = subprocess.run(
                [sys.executable, "-m", "robotd.robotctl", *args, "--json", "--socket", str(sock)],
                capture_output=True,
                text=True,
                timeout=60,
            )
            return r.returncode, [json.loads(x) for x in r.stdout.splitlines()]

        rc, out = ctl("rotate", "30")
        job_id = out[-1]["job"]["id"]
        _, jobs = ctl("jobs")
        _, logs = ctl("logs")
    finally:
        stack.close()
    summary = [e for e in logs if e.get("message") == "job_summary"]
    assert (0, "succeeded", job_id) == (rc, jobs[0]["jobs"][0]["state"], summary[-1]["job_id"])
