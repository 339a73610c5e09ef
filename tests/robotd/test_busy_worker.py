"""robotd against a worker whose database another process holds locked at a learn's end:
the job waits for a retry with its frames kept, and the next try stores the visit; on its
last try it fails saying busy."""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from offload.spool import Spool
from robotd.inprocess import InProcess
from robotd.jobs import Job
from robotd.settings import load_settings
from robotd.stack import Stack
from tests.offload.conftest import thread_worker

pytestmark = pytest.mark.timeout(60)
KITCHEN = "sim://?world=demo&place=kitchen&speed=8&heading=37"


@contextmanager
def _robotd(tmp_path: Path, max_attempts: int) -> Iterator[tuple[InProcess, Path]]:
    """robotd in-process on the sim base and its worker's database file; the worker waits
    0.2 s for a lock (the test's monkeypatch of vision.db_file.BUSY_TIMEOUT_S)."""
    db = tmp_path / "places.sqlite"
    with thread_worker(db) as ep:
        cfg = Stack(tmp_path).robotd_config(
            "d",
            "sim://",
            "sim://?robot=sim",
            ep,
            insecure=True,
            worker={"reply_timeout_s": 2.0, "retries": 0, "decision_timeout_s": 10.0},
            sweep={"settle_s": 0.0},
            jobs={"retry_after_s": 0.0, "max_attempts": max_attempts},
        )
        rp = InProcess(load_settings(cfg), KITCHEN)
        try:
            yield rp, db
        finally:
            rp.close()


def _learn_while_locked(rp: InProcess, db: Path) -> Job:
    """A 6-frame learn while another process holds the database's write lock (as `offload
    db remove` would), the lock let go after it."""
    other = sqlite3.connect(db, isolation_level=None)
    other.execute("BEGIN IMMEDIATE")
    try:
        return rp.run("learn", place="lab", visit="A", frames=6, step_deg=60.0)
    finally:
        other.execute("ROLLBACK")
        other.close()


def test_a_learn_whose_end_finds_the_database_locked_keeps_its_frames(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A learn answered busy at its end waits for a retry, spool kept; the retry stores it."""
    monkeypatch.setattr("vision.db_file.BUSY_TIMEOUT_S", 0.2)  # the worker's wait for a lock
    with _robotd(tmp_path, max_attempts=3) as (rp, db):
        job = _learn_while_locked(rp, db)
        waiting = (
            job.state,
            (job.error or "").startswith("offload worker busy: "),
            Spool(rp.daemon.s.spool_dir).seqs(job.params["sweep_id"]),
        )
        assert rp.daemon.run_once()
        done = rp.store.get(job.id)
    assert (("interrupted", True, list(range(6))), "succeeded", 6) == (
        waiting,
        done.state,
        done.result["stored"]["sets"],  # type: ignore[index]
    )


def test_a_learn_failed_on_a_busy_end_does_not_say_the_worker_may_have_stored_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A learn whose last try's end was answered busy (the database locked: nothing was
    stored) fails saying busy, not that the worker may have stored the visit (a lab's walk
    read that during a long `offload db reextract`)."""
    monkeypatch.setattr("vision.db_file.BUSY_TIMEOUT_S", 0.2)
    with _robotd(tmp_path, max_attempts=1) as (rp, db):
        job = _learn_while_locked(rp, db)
    assert ("failed", True, False) == (
        job.state,
        (job.error or "").startswith("offload worker busy: "),
        "may have stored" in (job.error or ""),
    ), job.error
