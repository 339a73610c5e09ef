"""A job's record says what its worker link cost it: a real worker killed and started
again mid-sweep leaves a job that succeeded, never interrupted, whose progress counts the
reconnects and the frames sent again, which `robotctl job ID` says; a clean job says none."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from robotd.stack import Stack, free_port, request, wait_for, wait_job

pytestmark = pytest.mark.timeout(240)
ROOT = Path(__file__).resolve().parents[2]
FRAMES = 12


def _job_said(sock: Path, job_id: int) -> list[str]:
    r = subprocess.run(
        [sys.executable, "-m", "robotd.robotctl", "job", str(job_id), "--socket", str(sock)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert 0 == r.returncode, r.stderr
    return r.stdout.splitlines()


@pytest.fixture(scope="module")
def restarted(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[Path, dict[str, Any], dict[str, Any]]]:
    """A learn sweep whose worker was SIGKILLed after 4 frames and started again at once,
    then a learn sweep with the worker up throughout: robotd's socket and both jobs."""
    stack = Stack(tmp_path_factory.mktemp("link"))
    try:
        port = free_port()
        db = stack.root / "empty.sqlite"
        endpoint = stack.worker(db, port, name="w")
        cfg = stack.robotd_config(
            "robotd",
            "sim://?world=demo&place=office&speed=8",
            "sim://?robot=sim",
            endpoint,
            sweep={"settle_s": 0.1},
            # tries enough to outlast the worker's start-up: the job never waits for it
            worker={"reply_timeout_s": 2.0, "retries": 10},
        )
        sock = stack.robotd(cfg)
        asked = {"cmd": "sweep", "place": "office", "frames": FRAMES}
        job = request(sock, {**asked, "visit": "T"})["job"]

        def sent() -> int:
            got = request(sock, {"cmd": "job", "id": job["id"]})["job"]
            return int(got["progress"].get("frames_sent", 0))

        wait_for(lambda: sent() >= 4, 60.0, "4 frames sent")
        stack.kill("w")
        stack.worker(db, port, name="w")
        hit = wait_job(sock, job["id"], 120.0)
        clean = wait_job(sock, request(sock, {**asked, "visit": "U"})["job"]["id"], 120.0)
        yield sock, hit, clean
    finally:
        stack.close()


def test_a_worker_restarted_mid_sweep_is_in_the_jobs_record(
    restarted: tuple[Path, dict[str, Any], dict[str, Any]],
) -> None:
    """The job succeeded with every frame, uninterrupted, its progress counting at least
    one reconnect and the frames the new worker was sent again (4 or more)."""
    _, hit, _ = restarted
    p = hit["progress"]
    assert ("succeeded", FRAMES, 0, True, True) == (
        hit["state"],
        hit["result"]["frames"],
        hit["interruptions"],
        p.get("reconnects", 0) >= 1,
        p.get("frames_replayed", 0) >= 4,
    ), p


def test_robotctl_job_says_what_the_worker_link_cost(
    restarted: tuple[Path, dict[str, Any], dict[str, Any]],
) -> None:
    """`robotctl job ID`: `worker link: N reconnect(s), M frames sent again`."""
    sock, hit, _ = restarted
    n, m = hit["progress"]["reconnects"], hit["progress"]["frames_replayed"]
    want = f"worker link: {n} reconnect{'s' * (n != 1)}, {m} frames sent again"
    assert want in _job_said(sock, hit["id"])


def test_a_job_the_link_cost_nothing_says_no_worker_link(
    restarted: tuple[Path, dict[str, Any], dict[str, Any]],
) -> None:
    """A sweep with its worker up throughout records no link cost and shows no such line."""
    sock, _, clean = restarted
    said = _job_said(sock, clean["id"])
    assert ("succeeded", None, None, []) == (
        clean["state"],
        clean["progress"].get("reconnects"),
        clean["progress"].get("frames_replayed"),
        [line for line in said if line.startswith("worker link")],
    ), said
