"""robotd against a worker whose database another process holds locked at a learn's end:
the job waits for a retry with its frames kept, and the next try stores the visit."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from offload.spool import Spool
from robotd.inprocess import InProcess
from robotd.settings import load_settings
from robotd.stack import Stack
from tests.offload.conftest import thread_worker

pytestmark = pytest.mark.timeout(60)
KITCHEN = "sim://?world=demo&place=kitchen&speed=8&heading=37"


def test_a_learn_whose_end_finds_the_database_locked_keeps_its_frames(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A learn answered busy at its end waits for a retry, spool kept; the retry stores it."""
    monkeypatch.setattr("vision.db_file.BUSY_TIMEOUT_S", 0.2)  # the worker's wait for a lock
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
            jobs={"retry_after_s": 0.0, "max_attempts": 3},
        )
        rp = InProcess(load_settings(cfg), KITCHEN)
        try:
            other = sqlite3.connect(db, isolation_level=None)
            other.execute("BEGIN IMMEDIATE")  # another process writing: `offload db remove`
            try:
                job = rp.run("learn", place="lab", visit="A", frames=6, step_deg=60.0)
            finally:
                other.execute("ROLLBACK")
                other.close()
            waiting = (
                job.state,
                (job.error or "").startswith("offload worker busy: "),
                Spool(rp.daemon.s.spool_dir).seqs(job.params["sweep_id"]),
            )
            assert rp.daemon.run_once()
            done = rp.store.get(job.id)
        finally:
            rp.close()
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
            jobs={"retry_after_s": 0.0, "max_attempts": 1},
        )
        rp = InProcess(load_settings(cfg), KITCHEN)
        try:
            other = sqlite3.connect(db, isolation_level=None)
            other.execute("BEGIN IMMEDIATE")
            try:
                job = rp.run("learn", place="lab", visit="A", frames=6, step_deg=60.0)
            finally:
                other.execute("ROLLBACK")
                other.close()
        finally:
            rp.close()
    assert ("failed", True, False) == (
        job.state,
        (job.error or "").startswith("offload worker busy: "),
        "may have stored" in (job.error or ""),
    ), job.error
