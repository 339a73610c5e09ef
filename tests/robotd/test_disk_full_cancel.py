"""`robotctl cancel` of a job a full disk holds (robotd.held), for real: the state dir on
tests/robotd/test_disk_full.py's 2 MB tmpfs filled by a file (root, where mounting is
allowed), robotd in-process with its control socket, robotctl as a process."""

from __future__ import annotations

import os
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import pytest

from robotd.control import ControlServer
from robotd.errors import DiskFullJobError, JobEndedError
from robotd.held import DiskFull
from robotd.inprocess import InProcess
from robotd.jobs import JobStore
from robotd.settings import load_settings
from robotd.stack import Stack, free_port
from tests.robotd import test_disk_full as full
from tests.robotd.conftest import robotctl

pytestmark = pytest.mark.timeout(90)

tmpfs = full.tmpfs  # the 2 MB tmpfs, mounted for the test


@pytest.fixture
def held(tmp_path: Path, tmpfs: Path) -> Iterator[tuple[InProcess, ControlServer, int, Path]]:
    """robotd with a learn held for a full disk a frame or two in (its interruption written
    or not, as the bytes left allow: the job store says interrupted or running), its control
    socket served; and the file filling the disk to its last byte. A reader holds a
    snapshot of the job store meanwhile (a `sqlite3` shell left in a transaction), so that
    its WAL must grow for every write: else the store writes over the WAL's own blocks and
    takes a cancel on the full disk (tests/robotd/test_full_disk_cancel.py)."""
    stack = Stack(tmp_path / "w")
    try:
        endpoint = stack.worker(tmp_path / "places.sqlite", free_port(), insecure=True)
        s = load_settings(full._config(tmp_path, tmpfs / "state", endpoint))
        rp = InProcess(s, full.KITCHEN)
        srv = ControlServer(tmp_path / "c.sock", rp.daemon.handle, rp.bus, None)
        srv.start()
        reader = sqlite3.connect(s.jobs_db, isolation_level=None)
        try:
            job = rp.store.enqueue("learn", {"place": "kitchen", "visit": "A"})
            reader.execute("PRAGMA wal_autocheckpoint=0")  # its write is left in the WAL
            reader.execute("UPDATE jobs SET progress = progress")
            reader.execute("BEGIN")
            reader.execute("SELECT count(*) FROM jobs").fetchone()
            fill = full._fill(tmpfs, leave_bytes=60_000)
            rp.daemon.run_once()
            assert job.id == (rp.daemon.disk.status or {}).get("job_id")
            full._fill(tmpfs)  # the bytes the held job left: its cancel must not fit
            yield rp, srv, job.id, fill
        finally:
            reader.close()
            srv.close()
            rp.close()
    finally:
        stack.close()


def test_a_held_job_cancelled_on_a_full_disk_does_not_resume_and_is_written_once_it_can(
    held: tuple[InProcess, ControlServer, int, Path],
) -> None:
    """`robotctl cancel` of a held job whose store cannot be written says it is cancelled,
    kept in memory until the disk has room; the job ends for its followers, the robot does
    not turn again once space is freed, and the job is then written cancelled, its spool
    gone."""
    rp, srv, job_id, fill = held
    heading = rp.true_heading_deg()
    done = robotctl("--socket", str(srv.path), "cancel", str(job_id))
    during = rp.store.get(job_id).state
    ended = [e["job"]["state"] for e in rp.bus.recent(event="job_finished")]
    fill.unlink()
    for _ in range(3):
        rp.daemon.run_once()
    got = rp.store.get(job_id)
    spool = rp.daemon.s.spool_dir / str(got.sweep_id)
    assert (
        (0, True, True, True, ["cancelled"])
        == (
            done.returncode,
            done.stdout.startswith(f"job {job_id}: cancelled; it was held for a full disk"),
            "keeps the cancel in memory" in done.stdout,
            during in ("running", "interrupted"),  # not cancelled: the store cannot say it yet
            ended[:1],
        )
    ), done.stdout + done.stderr
    assert ("cancelled", "while held for a full disk", False, heading) == (
        got.state,
        (got.error or "")[-26:],
        spool.exists(),
        rp.true_heading_deg(),
    ), got


def test_a_held_job_whose_interruption_is_written_is_cancelled_at_once(
    held: tuple[InProcess, ControlServer, int, Path],
) -> None:
    """With some room, less than 1 MB (the held job's interruption written), `robotctl
    cancel` writes the cancel at once; status then says the disk is full with no job held,
    and a new job is refused naming the one cancelled."""
    rp, srv, job_id, fill = held
    os.truncate(fill, fill.stat().st_size - 300_000)
    rp.daemon.run_once()  # the owed write goes in; still held (under ROOM_BYTES)
    done = robotctl("--socket", str(srv.path), "cancel", str(job_id))
    status = robotctl("--socket", str(srv.path), "status")
    with pytest.raises(DiskFullJobError) as refused:
        rp.daemon.enqueue("rotate", {"angle_deg": 10.0})
    assert (0, f"job {job_id}: cancelled; it was held for a full disk and does not resume") == (
        done.returncode,
        done.stdout.strip(),
    ), done.stdout + done.stderr
    assert ("cancelled", True, False, True) == (
        rp.store.get(job_id).state,
        "DISK FULL" in status.stdout,
        f"job {job_id} held" in status.stdout,
        f"job {job_id} was cancelled while held" in str(refused.value),
    ), status.stdout


def test_a_job_whose_end_waits_for_the_disk_cannot_be_cancelled(tmpfs: Path) -> None:
    """A job that ended (succeeded) while the disk was full, its end not yet written, is
    refused a cancel as already ended, and its end is written once there is room."""
    store = JobStore(tmpfs / "state" / "jobs.sqlite")
    try:
        job = store.enqueue("rotate", {"angle_deg": 10.0})
        store.claim_next()
        fill = full._fill(tmpfs)
        disk = DiskFull((tmpfs / "state",), lambda *a, **k: None)
        disk.hold(job.id, "full", lambda: store.finish(job.id, "succeeded"), ended="succeeded")
        with pytest.raises(JobEndedError) as refused:
            disk.cancel(job.id, lambda: store.finish(job.id, "cancelled"))
        fill.unlink()
        cleared, got = disk.clear(), store.get(job.id).state
    finally:
        store.close()
    assert (True, True, "succeeded") == (
        f"job {job.id} already succeeded" in str(refused.value),
        cleared,
        got,
    ), refused.value


def test_a_stop_while_a_job_is_held_on_a_full_disk_cancels_it_for_good(
    held: tuple[InProcess, ControlServer, int, Path],
) -> None:
    """`robotctl stop` while a full disk holds a job (the store still says running) ends
    the held job as a cancel does: once space is freed it is written cancelled and the
    robot does not turn again (it resumed and turned all the way)."""
    rp, srv, job_id, fill = held
    heading = rp.true_heading_deg()
    robotctl("--socket", str(srv.path), "stop")
    fill.unlink()
    for _ in range(3):
        rp.daemon.run_once()
    got = rp.store.get(job_id)
    assert ("cancelled", "stopped by robotctl stop while held for a full disk", heading) == (
        got.state,
        got.error,
        rp.true_heading_deg(),
    ), got
