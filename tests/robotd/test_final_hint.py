"""A job that fails on its last try, which no link check follows, says what that try heard:
behind a pool broker with no worker, the broker's words, and no key hint (its CURVE
handshake succeeded), as the waiting reason of the try before said once its check was in.
Real robotd, a real `offload pool` process and real keys on loopback, followed with
robotctl."""

from __future__ import annotations

from pathlib import Path

import pytest

from robotd.stack import Stack, free_port, request, wait_for
from tests.robotd.conftest import robotctl

pytestmark = pytest.mark.timeout(120)
BROKER_SAID = (
    "no worker available; it said: no offload worker has joined the pool: start `offload "
    "serve --connect` on a worker host)"
)


def test_a_job_failed_behind_a_pool_without_workers_has_no_key_hint(tmp_path: Path) -> None:
    """A sweep tried twice against a CURVE pool broker with no worker: `robotctl sweep`'s
    waiting line and its failure, and `robotctl job 1`, each say what the broker said; the
    failure sends the lab to no keys (before, the last try's error gained the key hint the
    waiting reason had dropped)."""
    stack = Stack(tmp_path)
    k = stack.keys()
    front, back = (f"tcp://127.0.0.1:{free_port()}" for _ in range(2))
    stack.start(
        "pool",
        ["-m", "offload.cli", "pool", "--frontend", front, "--backend", back, "--keys", str(k)],
    )
    try:
        wait_for(lambda: "pool_serving" in stack.log_text("pool"), 30.0, "the pool broker")
        sock = stack.robotd(
            stack.robotd_config(
                "robotd",
                "sim://?speed=8",
                "sim://?robot=sim",
                front,
                sweep={"settle_s": 0.0},
                worker={"reply_timeout_s": 0.3, "retries": 0},
                jobs={"retry_after_s": 1.0, "max_attempts": 2},
            )
        )
        swept = robotctl("--socket", str(sock), "sweep")
        job = request(sock, {"cmd": "job", "id": 1})["job"]
    finally:
        stack.close()
    lines = swept.stdout.splitlines()
    waiting = next(line for line in lines if line.startswith("job 1 waiting"))
    failed = next(line for line in lines if line.startswith("job 1 failed: "))
    assert (1, "failed", True, True, False, False) == (
        swept.returncode,
        job["state"],
        waiting.endswith(BROKER_SAID),
        failed.endswith(BROKER_SAID) and failed == f"job 1 failed: {job['error']}",
        "server_public_key" in failed,
        "this robot's key" in failed,
    ), swept.stdout
