"""What `robotctl status`, `jobs`, `job` and `cancel` say of jobs a stop cancelled while the
full disk would not take the cancel (robotd keeps it in memory and writes it before any
claim: Daemon.stop_pending), for real: test_full_disk_cancel.py's 2 MB tmpfs (root only),
its in-process robotd with rotates 1-3 queued and a reader pinning the job store's WAL, so
every write must grow it; robotctl as a process. Before, status counted the three as
queued and `jobs` showed them queued, though none would ever be claimed."""

from __future__ import annotations

import json
from typing import Any

import pytest

from robotd.control import ControlServer
from robotd.inprocess import InProcess
from tests.robotd import test_full_disk_cancel as full_cancel
from tests.robotd.conftest import robotctl

pytestmark = pytest.mark.timeout(90)

tmpfs = full_cancel.tmpfs  # the 2 MB tmpfs, mounted for the test
pinned = full_cancel.pinned  # robotd in-process, rotates 1-3 queued, the disk full

Pinned = tuple[InProcess, ControlServer, Any, Any]
NOT_WRITTEN = "cancelled by robotctl stop (not yet written: the disk is full)"


def _stopped(pinned: Pinned) -> str:
    """`robotctl stop` on the full disk, its cancel owed; robotd's control socket."""
    rp, srv, _, _ = pinned
    done = robotctl("--socket", str(srv.path), "stop")
    assert (0, [1, 2, 3]) == (done.returncode, rp.daemon.stop_pending[0]), done.stderr  # type: ignore[index]
    return str(srv.path)


def _json(sock: str, *args: str) -> dict[str, Any]:
    done = robotctl("--socket", sock, "--json", *args)
    return json.loads(done.stdout)  # type: ignore[no-any-return]


def test_status_counts_no_job_a_stop_cancelled_on_the_full_disk_as_queued(
    pinned: Pinned,
) -> None:
    """`robotctl status` says 0 queued, and its reply names the jobs cancelled but not yet
    written; the job store still says they are queued."""
    rp, _, _, _ = pinned
    sock = _stopped(pinned)
    text = robotctl("--socket", sock, "status")
    reply = _json(sock, "status")
    assert (
        True,
        0,
        {"job_ids": [1, 2, 3], "reason": "cancelled by robotctl stop", "recorded": False},
        ["queued"] * 3,
    ) == (
        text.stdout.startswith("robotd: idle, up ")
        and ", 0 queued" in text.stdout
        and "jobs 1, 2, 3 cancelled by robotctl stop (not yet written: the disk is full):"
        " robotd claims none of them"
        in text.stdout,
        reply["queued"],
        reply["stop_pending"],
        [rp.store.get(i).state for i in (1, 2, 3)],
    ), text.stdout + text.stderr


def test_jobs_and_job_show_them_cancelled_not_yet_written(pinned: Pinned) -> None:
    """`robotctl jobs` and `robotctl job ID` show the three cancelled, not yet written
    for the full disk, `recorded` false."""
    sock = _stopped(pinned)
    jobs = _json(sock, "jobs")["jobs"]
    one = robotctl("--socket", sock, "job", "2")
    assert (
        [("cancelled", NOT_WRITTEN, False)] * 3,
        0,
        ["job 2 rotate: cancelled", f"error: {NOT_WRITTEN}"],
    ) == (
        [(j["state"], j["error"], j["recorded"]) for j in jobs],
        one.returncode,
        [line for line in one.stdout.splitlines() if line.startswith(("job 2", "error"))],
    ), one.stdout + one.stderr


def test_a_cancel_of_a_job_the_stop_cancelled_says_it_is_cancelled(pinned: Pinned) -> None:
    """`robotctl cancel 2` after the stop exits 0, job 2 cancelled: not "not cancelled, it
    is still queued" for the full disk, which its own cancel would meet."""
    sock = _stopped(pinned)
    done = robotctl("--socket", sock, "cancel", "2")
    assert (0, "job 2: cancelled") == (done.returncode, done.stdout.strip()), done.stderr


def test_once_the_disk_takes_the_cancel_jobs_show_it_recorded(pinned: Pinned) -> None:
    """Once there is room and the loop writes the owed cancel, status names no pending
    stop and `jobs` shows the store's own cancel, `recorded` no longer false."""
    rp, _, fill, reader = pinned
    sock = _stopped(pinned)
    reader.execute("COMMIT")
    fill.unlink()
    ran = rp.daemon.run_once()
    reply = _json(sock, "status")
    jobs = _json(sock, "jobs")["jobs"]
    assert (False, None, 0, [("cancelled", "cancelled by robotctl stop", None)] * 3) == (
        ran,
        reply["stop_pending"],
        reply["queued"],
        [(j["state"], j["error"], j.get("recorded")) for j in jobs],
    )
