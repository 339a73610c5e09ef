"""The durable job queue: SQLite (WAL) under the state directory, after huey's storage.

Jobs are ``learn`` (sweep to learn a place, params place/visit), ``localise`` (sweep to
localise) and ``rotate`` (params angle_deg). States: queued -> running -> succeeded | failed |
cancelled; a job found ``running`` when robotd starts was cut short by a crash or a reboot and
becomes ``interrupted``, then is resumed (claimed again) or failed, per ``jobs.on_interrupted``.
Every job moves the robot, so at most one is running at a time (the dequeue is exclusive).
History is kept with results, pruned to the newest ``history_keep`` finished jobs.
Times are seconds from an injectable clock (``time.time`` by default). The file carries
its schema version (``PRAGMA user_version``): one from a newer robotd, or one that fails
SQLite's ``quick_check``, is refused at open with a DatabaseError naming the file
(robotd.jobs_file, which holds the schema).
"""

from __future__ import annotations

import builtins
import json
import sqlite3
import threading
import time
import uuid
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from robotd.errors import JobEndedError, JobError, NoSuchJobError
from robotd.jobs_file import not_understood, open_jobs_db, store_error
from robotd.words import counted
from vision.db_file import rollback

_T = TypeVar("_T")

KINDS = ("learn", "localise", "rotate")
FINISHED = ("succeeded", "failed", "cancelled")
STATES = ("queued", "running", "interrupted", *FINISHED)


@dataclass(frozen=True)
class Job:
    """One row of the queue. `progress` survives crashes (frames_sent, start heading)."""

    id: int
    kind: str
    params: dict[str, Any]
    state: str
    created_s: float
    started_s: float | None = None
    finished_s: float | None = None
    attempts: int = 0
    interruptions: int = 0
    cancel_requested: bool = False
    progress: dict[str, Any] = field(default_factory=dict)
    result: dict[str, Any] | None = None
    error: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def sweep_id(self) -> str | None:
        """The sweep the job is on now: its params' one, or the one it started again under
        after its base link was lost (robotd.base_link); None for a rotate."""
        sweep_id = self.progress.get("sweep_id") or self.params.get("sweep_id")
        return sweep_id if isinstance(sweep_id, str) else None


def _row_to_job(row: sqlite3.Row) -> Job:
    return Job(
        id=row["id"],
        kind=row["kind"],
        params=json.loads(row["params"]),
        state=row["state"],
        created_s=row["created_s"],
        started_s=row["started_s"],
        finished_s=row["finished_s"],
        attempts=row["attempts"],
        interruptions=row["interruptions"],
        cancel_requested=bool(row["cancel_requested"]),
        progress=json.loads(row["progress"]),
        result=json.loads(row["result"]) if row["result"] is not None else None,
        error=row["error"],
    )


class JobStore:
    """The queue in one SQLite file. Thread-safe (one connection behind a lock): the control
    server's threads enqueue and cancel while the daemon loop claims and finishes."""

    def __init__(
        self,
        path: str | Path,
        clock: Callable[[], float] = time.time,
        history_keep: int = 1000,
    ) -> None:
        self.path = Path(path)
        self._clock = clock
        self._history_keep = history_keep
        self._lock = threading.Lock()
        self._db = open_jobs_db(path)

    # --- helpers --------------------------------------------------------------------
    def _tx(self, fn: Callable[[sqlite3.Connection], _T]) -> _T:
        with self._lock:
            try:
                self._db.execute("BEGIN IMMEDIATE")
                try:
                    out = fn(self._db)
                    self._db.execute("COMMIT")
                except BaseException:
                    rollback(self._db)
                    raise
                return out
            except sqlite3.Error as err:
                raise store_error(self.path, err) from err

    def _get(self, db: sqlite3.Connection, job_id: int) -> Job:
        row = db.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None:
            # AUTOINCREMENT: ids are never reused, so one below the last given was pruned
            last = db.execute("SELECT seq FROM sqlite_sequence WHERE name = 'jobs'").fetchone()
            if last is not None and 0 < job_id <= last["seq"]:
                raise NoSuchJobError(
                    f"job {job_id} is no longer in robotd's history: it keeps the newest "
                    f"{self._history_keep} finished jobs (jobs.history_keep)"
                )
            raise NoSuchJobError(f"no job with id {job_id}")
        return _row_to_job(row)

    # --- API ------------------------------------------------------------------------
    def enqueue(self, kind: str, params: dict[str, Any] | None = None) -> Job:
        """Queue a job. Sweeps get a stable `sweep_id`, so a resumed job continues the same
        sweep on the worker. Raises JobError for an unknown kind."""
        if kind not in KINDS:
            raise JobError(f"unknown job kind {kind!r}: expected one of {', '.join(KINDS)}")
        params = dict(params or {})
        if kind in ("learn", "localise"):
            params.setdefault("sweep_id", uuid.uuid4().hex)

        def fn(db: sqlite3.Connection) -> Job:
            cur = db.execute(
                "INSERT INTO jobs (kind, params, state, created_s) VALUES (?, ?, 'queued', ?)",
                (kind, json.dumps(params), self._clock()),
            )
            return self._get(db, int(cur.lastrowid or 0))

        return self._tx(fn)

    def get(self, job_id: int) -> Job:
        """The job `job_id`. Raises JobError when there is none."""
        return self._tx(lambda db: self._get(db, job_id))

    def list(
        self,
        limit: int = 50,
        states: tuple[str, ...] | None = None,
        kinds: tuple[str, ...] | None = None,
        since_s: float | None = None,
    ) -> builtins.list[Job]:
        """The newest `limit` jobs, newest first, optionally only those in `states`, of
        `kinds` and created at or after `since_s` (seconds, the store's clock)."""
        where: builtins.list[str] = []
        args: builtins.list[Any] = []
        for column, values in (("state", states), ("kind", kinds)):
            if values:
                where.append(f"{column} IN ({','.join('?' * len(values))})")
                args.extend(values)
        if since_s is not None:
            where.append("created_s >= ?")
            args.append(since_s)
        sql = "SELECT * FROM jobs"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY id DESC LIMIT ?"

        def fn(db: sqlite3.Connection) -> builtins.list[Job]:
            return [_row_to_job(r) for r in db.execute(sql, (*args, limit)).fetchall()]

        return self._tx(fn)

    # `builtins.list`: in the class body after `def list`, a bare `list` names that method.
    def recover(
        self, on_interrupted: str = "resume", max_attempts: int | None = None
    ) -> builtins.list[Job]:
        """At start-up: every job left `running` by a crash becomes `interrupted`. With
        on_interrupted == "fail" every interrupted job is then failed with the reason, the
        ones a stop or shutdown left `interrupted` too (a reboot through systemd is a
        SIGTERM: the odometry may restart all the same); a crashed one also once it has
        had `max_attempts` tries (a job that brings robotd down each time would otherwise
        be resumed, and crash it, for ever). A job waiting to run or resume whose kind or
        params this robotd does not know (a newer one queued it: PARAMS) is failed with the
        reason rather than run otherwise than asked. The caller drops a failed sweep's
        spool. Returns the crashed jobs and the failed ones."""

        def fn(db: sqlite3.Connection) -> list[Job]:
            crashed = [r["id"] for r in db.execute("SELECT id FROM jobs WHERE state = 'running'")]
            stopped = [
                r["id"] for r in db.execute("SELECT id FROM jobs WHERE state = 'interrupted'")
            ]
            for job_id in crashed:
                db.execute(
                    "UPDATE jobs SET state = 'interrupted', interruptions = interruptions + 1 "
                    "WHERE id = ?",
                    (job_id,),
                )
            ids = sorted(crashed + stopped)
            foreign = self._fail_not_understood(db)
            for job_id in ids:
                job = self._get(db, job_id)
                if job.state == "failed":
                    continue  # not understood (above)
                # a sweep's frames sent (the executor's progress key); a turn has none
                sent = job.progress.get("frames_sent", 0)
                done = (
                    "mid-turn" if job.kind == "rotate" else f"after {counted(sent, 'frame')} sent"
                )
                how = "a crash or reboot" if job_id in crashed else "robotd's shutdown or a reboot"
                if on_interrupted == "fail":
                    why = f"interrupted by {how} {done} (jobs.on_interrupted = fail)"
                elif job_id in stopped:
                    continue  # resumed, as it was left to be: a shutdown is no crash to count
                elif max_attempts is not None and job.attempts >= max_attempts:
                    why = (
                        "interrupted by a crash or reboot on its last of "
                        f"{counted(job.attempts, 'try', 'tries')} "
                        f"(jobs.max_attempts), {done}: not resumed again"
                    )
                else:
                    continue
                db.execute(
                    "UPDATE jobs SET state = 'failed', finished_s = ?, error = ? WHERE id = ?",
                    (self._clock(), why, job_id),
                )
            # the crashed, and the shut-down ones failed here (the others were reported
            # interrupted as robotd shut down)
            jobs = [self._get(db, i) for i in sorted(set(ids) | set(foreign))]
            return [j for j in jobs if j.id in crashed or j.state == "failed"]

        return self._tx(fn)

    def _fail_not_understood(self, db: sqlite3.Connection) -> builtins.list[int]:
        """Fail every job waiting to run or resume whose kind or params this robotd does
        not know (`not_understood`: a newer robotd queued it); returns their ids."""
        failed = []
        rows = db.execute(
            "SELECT * FROM jobs WHERE state IN ('queued', 'running', 'interrupted') ORDER BY id"
        ).fetchall()
        for job in map(_row_to_job, rows):
            why = not_understood(job.kind, job.params)
            if why is None:
                continue
            db.execute(
                "UPDATE jobs SET state = 'failed', finished_s = ?, error = ? WHERE id = ?",
                (
                    self._clock(),
                    f"not run: {why} (queued by a newer robotd?): run that robotd to"
                    " finish it, or queue it again with this one",
                    job.id,
                ),
            )
            failed.append(job.id)
        return failed

    def claim_next(self) -> Job | None:
        """Mark the next job running and return it: interrupted jobs first (they resume),
        then the oldest queued one. None while a job runs or nothing waits."""

        def fn(db: sqlite3.Connection) -> Job | None:
            if db.execute("SELECT 1 FROM jobs WHERE state = 'running'").fetchone():
                return None
            row = db.execute(
                "SELECT id FROM jobs WHERE state IN ('interrupted', 'queued') "
                "ORDER BY state = 'queued', id LIMIT 1"
            ).fetchone()
            if row is None:
                return None
            db.execute(
                "UPDATE jobs SET state = 'running', attempts = attempts + 1, error = NULL, "
                "started_s = COALESCE(started_s, ?) WHERE id = ?",
                (self._clock(), row["id"]),
            )
            return self._get(db, row["id"])

        return self._tx(fn)

    def set_progress(self, job_id: int, progress: dict[str, Any]) -> None:
        """Replace the job's durable progress (committed before the call returns)."""
        self._tx(
            lambda db: db.execute(
                "UPDATE jobs SET progress = ? WHERE id = ?", (json.dumps(progress), job_id)
            )
        )

    def finish(
        self,
        job_id: int,
        state: str,
        result: dict[str, Any] | None = None,
        error: str | None = None,
    ) -> Job:
        """End a running job as succeeded, failed or cancelled. Raises JobError otherwise."""
        if state not in FINISHED:
            raise JobError(f"cannot finish a job as {state!r}: expected one of {FINISHED}")

        def fn(db: sqlite3.Connection) -> Job:
            job = self._get(db, job_id)
            if job.state in FINISHED:
                return job  # already ended (e.g. cancelled by a stop); keep the first ending
            db.execute(
                "UPDATE jobs SET state = ?, finished_s = ?, result = ?, error = ? WHERE id = ?",
                (
                    state,
                    self._clock(),
                    json.dumps(result) if result is not None else None,
                    error,
                    job_id,
                ),
            )
            self._prune(db)
            return self._get(db, job_id)

        return self._tx(fn)

    def interrupt(self, job_id: int, reason: str | None = None) -> Job:
        """Mark a running job interrupted (robotd is shutting down, or the worker is away);
        it resumes like one a crash cut short. `reason` is kept in `error` meanwhile."""

        def fn(db: sqlite3.Connection) -> Job:
            db.execute(
                "UPDATE jobs SET state = 'interrupted', interruptions = interruptions + 1, "
                "error = ? WHERE id = ? AND state = 'running'",
                (reason, job_id),
            )
            return self._get(db, job_id)

        return self._tx(fn)

    def note_error(self, job_id: int, reason: str) -> Job:
        """Replace an interrupted job's reason (`interrupt`'s) with what was learnt since."""

        def fn(db: sqlite3.Connection) -> Job:
            db.execute(
                "UPDATE jobs SET error = ? WHERE id = ? AND state = 'interrupted'",
                (reason, job_id),
            )
            return self._get(db, job_id)

        return self._tx(fn)

    def cancel_all_waiting(
        self, reason: str, only: Iterable[int] | None = None
    ) -> builtins.list[int]:
        """Cancel every queued or interrupted job (a stop means: nothing moves next), or
        those of them in `only` (a stop written late: not a job queued since). Returns
        the ids cancelled."""

        def fn(db: sqlite3.Connection) -> list[int]:
            rows = db.execute(
                "SELECT id FROM jobs WHERE state IN ('queued', 'interrupted') ORDER BY id"
            )
            ids = [r["id"] for r in rows]
            if only is not None:
                ids = sorted(set(ids) & set(only))
            db.executemany(
                "UPDATE jobs SET state = 'cancelled', finished_s = ?, error = ? WHERE id = ?",
                [(self._clock(), reason, i) for i in ids],
            )
            return ids

        return self._tx(fn)

    def cancel(self, job_id: int) -> Job:
        """Cancel a queued or interrupted job at once; a running one is asked to stop (the
        executor sees `cancel_requested` between steps). Raises NoSuchJobError for a job not
        held, JobEndedError for a finished one."""

        def fn(db: sqlite3.Connection) -> Job:
            job = self._get(db, job_id)
            if job.state in FINISHED:
                raise JobEndedError(f"job {job_id} already {job.state}")
            if job.state == "running":
                db.execute("UPDATE jobs SET cancel_requested = 1 WHERE id = ?", (job_id,))
            else:
                # an interrupted job has run (its spooled frames go with it: the caller's)
                why = (
                    "cancelled before it ran"
                    if job.state == "queued"
                    else ("cancelled by robotctl cancel while interrupted")
                )
                db.execute(
                    "UPDATE jobs SET state = 'cancelled', finished_s = ?, error = ? WHERE id = ?",
                    (self._clock(), why, job_id),
                )
            return self._get(db, job_id)

        return self._tx(fn)

    def unfinished_sweeps(self) -> set[str]:
        """The sweep ids of every queued, running or interrupted job: the sweeps whose
        spooled frames may still be needed."""

        def fn(db: sqlite3.Connection) -> set[str]:
            rows = db.execute(
                "SELECT * FROM jobs WHERE state IN ('queued', 'running', 'interrupted')"
            )
            out = {_row_to_job(r).sweep_id for r in rows}
            return {s for s in out if s is not None}

        return self._tx(fn)

    def cancel_requested(self, job_id: int) -> bool:
        return self.get(job_id).cancel_requested

    def _prune(self, db: sqlite3.Connection) -> None:
        db.execute(
            "DELETE FROM jobs WHERE state IN ('succeeded', 'failed', 'cancelled') AND id NOT IN "
            "(SELECT id FROM jobs WHERE state IN ('succeeded', 'failed', 'cancelled') "
            "ORDER BY id DESC LIMIT ?)",
            (self._history_keep,),
        )

    def close(self) -> None:
        with self._lock:
            self._db.close()
