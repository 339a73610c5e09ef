"""`robotctl status` while the offload worker has gone quiet under a running sweep: said
at once, with how long and the tries left, not only once the tries have run out."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

from robotd.stack import Stack, free_port, request, wait_for
from tests.robotd.conftest import robotctl
from tests.robotd.test_robotctl import _in_the_office

pytestmark = pytest.mark.timeout(120)


def test_status_says_the_worker_has_not_answered_for_a_while(tmp_path: Path) -> None:
    """A learn's worker SIGSTOPped a few frames in: within seconds `status` says the worker
    has not answered for N s, at which try; the worker continued, the job succeeds and
    `status` says no more of it."""
    stack, port = Stack(tmp_path), free_port()
    cfg = _in_the_office(stack, port, settle_s=0.2, worker={"reply_timeout_s": 4.0, "retries": 3})
    try:
        stack.worker(stack.root / "empty.sqlite", port, insecure=True)
        sock = stack.robotd(cfg)
        robotctl("sweep", "--learn", "office", "--frames", "12", "--no-wait", "--socket", str(sock))

        def sent() -> int:
            job = request(sock, {"cmd": "job", "id": 1})["job"]
            return int(job["progress"].get("frames_sent", 0))

        wait_for(lambda: sent() >= 2, 30.0, "two frames", 0.02)
        worker = stack.procs["worker"]
        worker.send_signal(signal.SIGSTOP)
        try:
            wait_for(
                lambda: (
                    (request(sock, {"cmd": "status"})["worker"]["unanswered"] or {}).get(
                        "silent_s", 0
                    )
                    >= 3.0
                ),
                30.0,
                "the worker's silence",
            )
            quiet = robotctl("status", "--socket", str(sock))
        finally:
            worker.send_signal(signal.SIGCONT)
        wait_for(
            lambda: request(sock, {"cmd": "job", "id": 1})["job"]["state"] == "succeeded",
            60.0,
            "the learn",
        )
        after = robotctl("status", "--socket", str(sock))
    finally:
        stack.close()
    (line,) = [x for x in quiet.stdout.splitlines() if x.startswith("worker: ")]
    assert (True, True, "NO ANSWER" in after.stdout) == (
        f"; NO ANSWER from tcp://127.0.0.1:{port} for " in line,
        " requests unanswered, sent or queued to send; link try " in line
        and " of 4, then the job waits for the worker)" in line,
        False,
    ), quiet.stdout + after.stdout
