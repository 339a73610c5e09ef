"""`robotctl cancel` and `robotctl stop` of jobs that wait, on a full disk, for real: the
state dir on a 2 MB tmpfs filled by a file (root, where mounting is allowed; skipped
otherwise), robotd as a process or in-process with its control socket, robotctl as a
process, the worker away (nothing listens at its endpoint), so a learn waits to try again.
Before, both failed on the full disk with exit 1 and the jobs went on waiting to run."""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import tomli_w

from robotd.control import ControlServer
from robotd.inprocess import InProcess
from robotd.jobs import JobStore
from robotd.settings import load_settings
from robotd.stack import Stack, free_port, request, wait_for
from tests.robotd import test_disk_full as full
from tests.robotd.conftest import robotctl

pytestmark = pytest.mark.timeout(90)

tmpfs = full.tmpfs  # the 2 MB tmpfs, mounted for the test


def _config(stack: Stack, state_dir: Path) -> Path:
    """robotd's TOML: the sim base, its state in `state_dir`, a worker endpoint nothing
    listens at (a try fails within 0.5 s) and a minute's wait before the next try."""
    cfg = stack.robotd_config(
        "r",
        full.KITCHEN,
        "sim://?robot=sim",
        f"tcp://127.0.0.1:{free_port()}",
        insecure=True,
        sweep={"settle_s": 0.0},
        worker={"reply_timeout_s": 0.5, "retries": 0},
        jobs={"retry_after_s": 60.0, "max_attempts": 5},
    )
    import tomllib

    data = tomllib.loads(cfg.read_text())
    data["state_dir"] = str(state_dir)
    cfg.write_text(tomli_w.dumps(data))
    return cfg


@pytest.fixture
def waiting(tmp_path: Path, tmpfs: Path) -> Iterator[tuple[Path, Path]]:
    """robotd as a process with job 1, a learn, waiting for its worker and job 2, a rotate,
    queued behind it; then the disk holding its state filled. Yields its control socket
    and its job store's path."""
    stack = Stack(tmp_path / "s")
    try:
        sock = stack.robotd(_config(stack, tmpfs / "state"))
        request(sock, {"cmd": "sweep", "place": "kitchen", "visit": "A"})
        wait_for(lambda: request(sock, {"cmd": "status"})["state"] == "waiting", 30.0, "the wait")
        request(sock, {"cmd": "rotate", "angle_deg": 30.0})
        full._fill(tmpfs)
        yield sock, tmpfs / "state" / "jobs.sqlite"
    finally:
        stack.close()


def _states(db: Path) -> list[str]:
    """The jobs' states, oldest first, as the file says (read-only: the disk is full)."""
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as conn:
        return [r[0] for r in conn.execute("SELECT state FROM jobs ORDER BY id")]


def test_a_queued_job_is_cancelled_on_a_full_disk(waiting: tuple[Path, Path]) -> None:
    """`robotctl cancel` of a queued job, the disk full, cancels it (the job store writes
    over its WAL's own blocks) and exits 0; the job waiting for its worker stays."""
    sock, db = waiting
    done = robotctl("--socket", str(sock), "cancel", "2")
    assert (0, "job 2: cancelled", ["interrupted", "cancelled"]) == (
        done.returncode,
        done.stdout.strip(),
        _states(db),
    ), done.stdout + done.stderr


def test_a_stop_on_a_full_disk_cancels_the_waiting_jobs_and_ends_the_wait(
    waiting: tuple[Path, Path],
) -> None:
    """`robotctl stop`, the disk full, cancels the job waiting for its worker and the one
    queued, exits 0, and status no longer says a job waits to be tried again."""
    sock, db = waiting
    done = robotctl("--socket", str(sock), "stop")
    status = request(sock, {"cmd": "status"})
    assert (0, "stopped; cancelled waiting jobs: [1, 2]", ["cancelled", "cancelled"]) == (
        done.returncode,
        done.stdout.strip(),
        _states(db),
    ), done.stdout + done.stderr
    assert ("idle", None, 0) == (status["state"], status["waiting"], status["queued"]), status


# --- where the job store's WAL must grow all the same ----------------------------------------
@pytest.fixture
def pinned(tmp_path: Path, tmpfs: Path) -> Iterator[tuple[InProcess, ControlServer, Path, Any]]:
    """robotd in-process, its control socket served, rotates 1-3 queued; a reader (a
    `sqlite3` shell left in a transaction) holding a snapshot of its job store, so that the
    WAL cannot be started again and every write must grow it; then the disk filled. Yields
    robotd, the server, the file filling the disk and the reader's connection."""
    s = load_settings(_config(Stack(tmp_path / "s"), tmpfs / "state"))
    rp = InProcess(s, full.KITCHEN)
    srv = ControlServer(tmp_path / "c.sock", rp.daemon.handle, rp.bus, None)
    srv.start()
    reader = sqlite3.connect(s.jobs_db, isolation_level=None)
    try:
        rp.store.enqueue("rotate", {"angle_deg": 10.0})
        # a write of the reader's own, not checkpointed, so that its snapshot needs the WAL
        reader.execute("PRAGMA wal_autocheckpoint=0")
        reader.execute("UPDATE jobs SET progress = progress WHERE id = 1")
        reader.execute("BEGIN")
        reader.execute("SELECT count(*) FROM jobs").fetchone()
        for angle in (20.0, 30.0):  # appended to the WAL, grown to its last block
            rp.store.enqueue("rotate", {"angle_deg": angle})
        fill = full._fill(tmpfs)
        yield rp, srv, fill, reader
    finally:
        reader.close()
        srv.close()
        rp.close()


def test_a_cancel_the_full_disk_cannot_take_says_it_is_not_done_and_what_to_free(
    pinned: tuple[InProcess, ControlServer, Path, Any],
) -> None:
    """Where the cancel would need new space, `robotctl cancel` exits 1 saying the job is
    not cancelled, how much to free and where, and that `robotctl stop` works regardless,
    not that robotd resumes by itself (the job would run then); the job stays queued."""
    rp, srv, _, _ = pinned
    state = rp.daemon.s.state_dir
    done = robotctl("--socket", str(srv.path), "cancel", "2")
    assert (1, True, True, True, False, "queued") == (
        done.returncode,
        done.stderr.startswith(
            f"robotctl: job 2 is not cancelled, it is still queued: the disk holding {state} "
            "is full, 0 kB free"
        ),
        f"free at least 64 kB on it (`df -h {state}` shows it), then cancel it again"
        in done.stderr,
        "`robotctl stop` cancels it" in done.stderr,
        "resumes by itself" in done.stderr,
        rp.store.get(2).state,
    ), done.stdout + done.stderr


def test_a_stop_the_full_disk_cannot_take_is_kept_and_written_before_any_job_runs(
    pinned: tuple[InProcess, ControlServer, Path, Any],
) -> None:
    """Where the stop's cancel would need new space, `robotctl stop` exits 0 all the same;
    robotd keeps the cancel in memory and claims no job meanwhile, and once there is room
    writes it before any claim: the queued rotates never turn the robot."""
    rp, srv, fill, reader = pinned
    heading = rp.true_heading_deg()
    done = robotctl("--socket", str(srv.path), "stop")
    ran_while_full = rp.daemon.run_once()
    during = [rp.store.get(i).state for i in (1, 2, 3)]
    reader.execute("COMMIT")
    fill.unlink()
    ran_after = rp.daemon.run_once()
    assert (0, "stopped; cancelled waiting jobs: [1, 2, 3]") == (
        done.returncode,
        done.stdout.strip(),
    ), done.stdout + done.stderr
    assert (False, ["queued"] * 3, False, ["cancelled"] * 3, heading) == (
        ran_while_full,
        during,
        ran_after,
        [rp.store.get(i).state for i in (1, 2, 3)],
        rp.true_heading_deg(),
    )


def test_the_job_store_needs_no_new_space_to_cancel_with_a_long_history(tmpfs: Path) -> None:
    """With 300 finished jobs kept, a cancel and a stop's cancel of the waiting jobs on a
    disk filled to the last byte go in: the WAL, checkpointed after every commit, is
    written again over its own blocks."""
    store = JobStore(tmpfs / "state" / "jobs.sqlite", history_keep=300)
    try:
        for i in range(300):
            store.enqueue("learn", {"place": "p", "visit": str(i)})
            job = store.claim_next()
            assert job is not None
            store.set_progress(job.id, {"frames_sent": 36})
            store.finish(job.id, "succeeded", {"frames": 36})
        ids = [store.enqueue("rotate", {"angle_deg": 10.0}).id for _ in range(5)]
        full._fill(tmpfs)
        one = store.cancel(ids[0]).state
        rest = store.cancel_all_waiting("cancelled by robotctl stop")
    finally:
        store.close()
    assert ("cancelled", ids[1:]) == (one, rest)
