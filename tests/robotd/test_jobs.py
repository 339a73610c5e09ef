"""The durable job queue: states, exclusivity, recovery after a crash, history."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from robotd.errors import DatabaseError, JobError
from robotd.jobs import JobStore


@pytest.fixture
def store(tmp_path: Path) -> JobStore:
    s = JobStore(tmp_path / "jobs.sqlite", history_keep=10)
    yield s
    s.close()


def test_enqueue_starts_queued(store: JobStore) -> None:
    """A new job is queued."""
    assert "queued" == store.enqueue("localise").state


def test_sweeps_get_a_sweep_id(store: JobStore) -> None:
    """A sweep job gets a stable sweep id at enqueue."""
    job = store.enqueue("learn", {"place": "P", "visit": "A"})
    assert job.params["sweep_id"] == store.get(job.id).params["sweep_id"]


def test_unknown_kind_is_refused(store: JobStore) -> None:
    """An unknown job kind is a JobError."""
    with pytest.raises(JobError):
        store.enqueue("dance")


def test_one_motion_job_at_a_time(store: JobStore) -> None:
    """While one job runs, no other is claimed."""
    store.enqueue("rotate", {"angle_deg": 10})
    store.enqueue("rotate", {"angle_deg": 20})
    store.claim_next()
    assert store.claim_next() is None


def test_fifo_order(store: JobStore) -> None:
    """Jobs are claimed oldest first."""
    a = store.enqueue("rotate", {"angle_deg": 10})
    store.enqueue("rotate", {"angle_deg": 20})
    assert a.id == store.claim_next().id  # type: ignore[union-attr]


def test_finish_keeps_the_result(store: JobStore) -> None:
    """A finished job keeps its result in the history."""
    job = store.enqueue("rotate", {"angle_deg": 10})
    store.claim_next()
    store.finish(job.id, "succeeded", {"turned_deg": 9.8})
    assert {"turned_deg": 9.8} == store.get(job.id).result


def test_running_job_becomes_interrupted_after_a_crash(tmp_path: Path) -> None:
    """Reopening the store after a crash marks the running job interrupted."""
    path = tmp_path / "jobs.sqlite"
    s1 = JobStore(path)
    job = s1.enqueue("localise")
    s1.claim_next()
    s1.set_progress(job.id, {"frames_sent": 7})
    # No close: the process "died". A new store on the same file recovers.
    s2 = JobStore(path)
    s2.recover("resume")
    assert ("interrupted", 7) == (s2.get(job.id).state, s2.get(job.id).progress["frames_sent"])


def test_interrupted_job_is_resumed_first(tmp_path: Path) -> None:
    """An interrupted job is claimed before older queued ones."""
    s = JobStore(tmp_path / "jobs.sqlite")
    s.enqueue("rotate", {"angle_deg": 1})
    s.claim_next()
    later = s.enqueue("rotate", {"angle_deg": 2})
    s.recover("resume")
    s.enqueue("rotate", {"angle_deg": 3})
    first = s.claim_next()
    assert (1, "running", 2) == (first.id, first.state, first.attempts)  # type: ignore[union-attr]
    assert later.id == 2


def test_interrupted_job_fails_clearly_when_configured(tmp_path: Path) -> None:
    """With on_interrupted = fail the crashed job is failed with a reason."""
    s = JobStore(tmp_path / "jobs.sqlite")
    job = s.enqueue("localise")
    s.claim_next()
    s.recover("fail")
    got = s.get(job.id)
    assert ("failed", True) == (got.state, "interrupted by a crash" in (got.error or ""))


def test_cancel_queued_is_immediate(store: JobStore) -> None:
    """Cancelling a queued job ends it at once."""
    job = store.enqueue("localise")
    assert "cancelled" == store.cancel(job.id).state


def test_cancel_running_requests_a_stop(store: JobStore) -> None:
    """Cancelling a running job flags it for the executor."""
    job = store.enqueue("localise")
    store.claim_next()
    assert (True, "running") == (store.cancel(job.id).cancel_requested, store.get(job.id).state)


def test_cancel_finished_is_an_error(store: JobStore) -> None:
    """A finished job cannot be cancelled."""
    job = store.enqueue("localise")
    store.cancel(job.id)
    with pytest.raises(JobError, match="already cancelled"):
        store.cancel(job.id)


def test_history_is_pruned(store: JobStore) -> None:
    """Only the newest history_keep finished jobs are kept."""
    for _ in range(15):
        j = store.enqueue("rotate", {"angle_deg": 1})
        store.claim_next()
        store.finish(j.id, "succeeded", {})
    assert 10 == len(store.list(limit=100))


def test_a_pruned_job_is_said_pruned_not_unknown(store: JobStore) -> None:
    """A job pruned from the history is refused as such (robotctl wait 1 of a job that was),
    one never made as unknown."""
    for _ in range(11):
        j = store.enqueue("rotate", {"angle_deg": 1})
        store.claim_next()
        store.finish(j.id, "succeeded", {})
    said = []
    for job_id in (1, 12):
        with pytest.raises(JobError) as err:
            store.get(job_id)
        said.append(str(err.value))
    assert [
        "job 1 is no longer in robotd's history: it keeps the newest 10 finished jobs"
        " (jobs.history_keep)",
        "no job with id 12",
    ] == said


def test_shutdown_interrupt_leaves_job_to_resume(store: JobStore) -> None:
    """A job interrupted by shutdown is claimed again next."""
    job = store.enqueue("localise")
    store.claim_next()
    store.interrupt(job.id)
    assert job.id == store.claim_next().id  # type: ignore[union-attr]


def test_a_failed_interrupted_sweep_says_how_many_frames_it_had_sent(tmp_path: Path) -> None:
    """With on_interrupted = fail the reason counts the frames the sweep sent (frames_sent)."""
    s = JobStore(tmp_path / "jobs.sqlite")
    job = s.enqueue("localise")
    s.claim_next()
    s.set_progress(job.id, {"frames_sent": 9})
    s.recover("fail")
    assert "interrupted by a crash or reboot after 9 frames sent" in (s.get(job.id).error or "")


def test_a_job_store_from_a_newer_robotd_is_refused_at_open(tmp_path: Path) -> None:
    """A jobs.sqlite whose schema version is newer than this robotd's is refused by name."""
    import sqlite3

    path = tmp_path / "jobs.sqlite"
    JobStore(path).close()
    with sqlite3.connect(path) as db:
        db.execute("PRAGMA user_version = 2")
    with pytest.raises(DatabaseError, match="schema version 2, newer than this robotd's 1"):
        JobStore(path)


def test_a_damaged_job_store_is_refused_at_open(tmp_path: Path) -> None:
    """A jobs.sqlite with a damaged page is refused at open, saying so, not mid-job."""
    path = tmp_path / "jobs.sqlite"
    s = JobStore(path)
    for _ in range(200):
        s.enqueue("localise", {"note": "x" * 200})
    s.close()
    data = bytearray(path.read_bytes())
    page = 4096
    data[3 * page : 4 * page] = b"\xff" * page  # a page of the jobs table, torn
    path.write_bytes(bytes(data))
    with pytest.raises(DatabaseError) as err:
        JobStore(path)
    assert str(err.value).startswith(f"the job store {path} is damaged ("), str(err.value)
    assert "\n" not in str(err.value)  # one line, as a log line or robotctl shows it


@pytest.mark.parametrize(
    ("damage", "found"),
    [("torn", "database disk image is malformed"), ("zeroed", "file is not a database")],
)
def test_a_job_store_sqlite_cannot_read_is_said_to_be_damaged(
    tmp_path: Path, damage: str, found: str
) -> None:
    """A jobs.sqlite cut in half or overwritten with zeros (what SQLite refuses before its
    quick_check runs) is said to be damaged, with SQLite's words and what to do, as the
    docs say, not 'cannot open it ...; if it is damaged'."""
    path = tmp_path / "jobs.sqlite"
    s = JobStore(path)
    for _ in range(200):
        s.enqueue("localise", {"note": "x" * 200})
    s.close()
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2 + 100] if damage == "torn" else bytes(len(data)))
    with pytest.raises(DatabaseError) as err:
        JobStore(path)
    assert (
        f"the job store {path} is damaged ({found}): stop robotd and move it aside (robotd "
        "then starts an empty queue)"
    ) == str(err.value)


def test_cancelling_an_interrupted_job_does_not_say_it_never_ran(store: JobStore) -> None:
    """A job cancelled while interrupted says so, not `cancelled before it ran`."""
    job = store.enqueue("localise")
    store.claim_next()
    store.interrupt(job.id, "worker away")
    assert "cancelled by robotctl cancel while interrupted" == store.cancel(job.id).error


def test_queued_jobs_keep_their_order_across_a_restart(tmp_path: Path) -> None:
    """After a crash, the interrupted job goes first, then the queued ones oldest first."""
    path = tmp_path / "jobs.sqlite"
    s1 = JobStore(path)
    ids = [s1.enqueue("rotate", {"angle_deg": i}).id for i in range(6)]
    s1.claim_next()  # the first runs; then the crash
    s2 = JobStore(path)
    s2.recover("resume")
    order = []
    while (job := s2.claim_next()) is not None:
        order.append(job.id)
        s2.finish(job.id, "succeeded", {})
    assert ids == order


def test_a_job_queued_on_a_full_disk_is_refused_saying_so(store: JobStore) -> None:
    """On a full disk (SQLite's limit on the file's pages) enqueue says the disk is full,
    and no job is half-written."""
    store._db.execute("PRAGMA max_page_count = 8")  # the file may grow no further
    queued = 0
    with pytest.raises(DatabaseError, match="database or disk is full"):
        for _ in range(100):
            store.enqueue("localise", {"note": "x" * 3000})
            queued += 1
    assert queued == len(store.list(limit=1000))


def _queued_by_a_newer_robotd(path: Path, kind: str, params: dict[str, Any], state: str) -> int:
    """A job row as a newer robotd leaves it: a kind or params key this one lacks."""
    import json
    import sqlite3

    JobStore(path).close()
    with sqlite3.connect(path) as db:
        cur = db.execute(
            "INSERT INTO jobs (kind, params, state, created_s) VALUES (?, ?, ?, 0)",
            (kind, json.dumps(params), state),
        )
    db.close()
    return int(cur.lastrowid or 0)


@pytest.mark.parametrize("state", ["queued", "interrupted", "running"])
def test_a_job_with_params_this_robotd_does_not_know_is_failed_at_recovery(
    tmp_path: Path, state: str
) -> None:
    """A sweep a newer robotd queued or left interrupted with a key this one lacks is
    failed naming the key, not run otherwise than asked; it is not claimed."""
    path = tmp_path / "jobs.sqlite"
    params = {"sweep_id": "s1", "full": True, "spiral_deg": 30}
    job_id = _queued_by_a_newer_robotd(path, "localise", params, state)
    s = JobStore(path)
    recovered = s.recover()
    got = s.get(job_id)
    assert ([job_id], "failed", None) == ([j.id for j in recovered], got.state, s.claim_next())
    assert (
        "not run: its params hold spiral_deg, which this robotd's localise does not know"
        " (queued by a newer robotd?): run that robotd to finish it, or queue it again with"
        " this one"
    ) == got.error


def test_a_job_of_a_kind_this_robotd_does_not_know_is_failed_at_recovery(tmp_path: Path) -> None:
    """A newer robotd's new kind of job is failed naming the kind, not left queued for ever."""
    path = tmp_path / "jobs.sqlite"
    job_id = _queued_by_a_newer_robotd(path, "dock", {}, "queued")
    s = JobStore(path)
    s.recover()
    got = s.get(job_id)
    assert ("failed", True) == (
        got.state,
        "a 'dock' job, which this robotd does not" in (got.error or ""),
    )


def test_jobs_this_robotd_queued_are_left_to_run_at_recovery(tmp_path: Path) -> None:
    """Every key robotd's own requests put in a job's params is known: nothing is failed."""
    s = JobStore(tmp_path / "jobs.sqlite")
    ids = [
        s.enqueue("learn", {"place": "P", "visit": "A", "full": False, "frames": 3,
                            "step_deg": 10.0}).id,
        s.enqueue("localise", {"full": True, "frames": 6, "step_deg": 10.0,
                               "coarse_deg": 30.0, "stop_on": "area"}).id,
        s.enqueue("rotate", {"angle_deg": 10.0}).id,
    ]  # fmt: skip
    s.recover()
    assert ["queued"] * 3 == [s.get(i).state for i in ids]
