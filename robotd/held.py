"""A job held while the disk holding robotd's state is full, so that robotd stays up.

A frame the spool cannot write, or a job store write that fails for a full disk, ends
nothing: the job is held (kept to resume from its spooled frames, as after a crash), the
job store write it still owes (its interruption, or its end) is tried again on every turn
of the loop, and robotd refuses new jobs with a 'disk full' error until the write is in
and the disk has room again (robotd.diskspace.ROOM_BYTES), then resumes the job by itself.
`robotctl cancel` of the held job ends it there: the cancel replaces the write it owed, is
kept in memory until the job store takes it, and the job does not resume (robotd still
takes no new job until there is room). Without the hold robotd exited 1 on the failed write, and
at the next start, the disk still full, exited 2, which systemd does not restart.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import structlog

from robotd.diskspace import ROOM_BYTES, has_room
from robotd.errors import DiskFullError, DiskFullJobError, JobEndedError
from vision.db_file import free_bytes

log = structlog.get_logger("robotd")


@dataclass
class _Held:
    job_id: int | None  # None: the disk filled between jobs (a claim failed)
    reason: str
    since_s: float
    write: Callable[[], object] | None  # the job store write still owed
    ended: str | None = None  # how the job ended, where `write` records that (not resumed)
    cancelled: int | None = None  # the held job robotctl cancelled (job_id is None then)


class DiskFull:
    """robotd's full-disk state: `hold()` a job, `clear()` on each turn of the loop (True
    once nothing is held), `refuse()` a new job meanwhile, `cancel()` the held one. The
    loop holds and clears, the control server's threads cancel: a lock keeps them apart."""

    def __init__(
        self,
        folders: tuple[Path, ...],
        publish: Callable[..., None],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._folders = folders  # the state dir and the spool dir: both must have room
        self._publish = publish
        self._clock = clock
        self._held: _Held | None = None
        self._lock = threading.Lock()

    def hold(
        self,
        job_id: int | None,
        reason: str,
        write: Callable[[], object] | None,
        ended: str | None = None,
    ) -> None:
        """Hold job `job_id` (its frames stay spooled) for a full disk; `write` is the job
        store write it owes, tried now and on each `clear()` until it is in: its end, where
        it `ended` (succeeded, failed, cancelled), else its interruption, to resume."""
        with self._lock:
            self._held = _Held(job_id, reason, self._clock(), write, ended)
            log.warning("disk_full_job_held", held_job_id=job_id, error=reason)
            self._publish("job_held", job_id=job_id, reason=reason)
            self._write()

    def cancel(self, job_id: int, write: Callable[[], object]) -> bool | None:
        """robotctl cancel of `job_id` where it is the held job: it is not to resume, and
        `write` (the job store's record of the cancel) replaces the write it owed, tried now
        and on each `clear()` until it is in. Returns whether it is in (False: kept in
        memory meanwhile); None where `job_id` is not held (nor cancelled, unrecorded).
        Raises JobEndedError where the held job has ended, its end not yet written."""
        with self._lock:
            h = self._held
            if h is None or job_id not in (h.job_id, h.cancelled):
                return None
            if h.job_id == job_id and h.ended is not None:
                raise JobEndedError(
                    f"job {job_id} already {h.ended} (robotd writes that to the job store once"
                    " the disk has room)"
                )
            if h.cancelled == job_id and h.write is None:
                return None  # recorded: the store says it has ended
            if h.job_id == job_id:
                h.job_id, h.cancelled, h.write = None, job_id, write
                log.warning("disk_full_held_job_cancelled", cancelled_job_id=job_id)
            return self._write()

    def _write(self) -> bool:
        h = self._held
        if h is None or h.write is None:
            return True
        try:
            h.write()
        except DiskFullError as err:
            h.reason = str(err)
            return False
        h.write = None
        return True

    def clear(self) -> bool:
        """Whether nothing is held: the owed write is in and every folder has room again
        (then the held job resumes as the next claim)."""
        with self._lock:
            h = self._held
            if h is None:
                return True
            if not self._write() or not has_room(*self._folders):
                return False
            self._held = None
        log.info(
            "disk_space_back",
            held_job_id=h.job_id,
            held_s=round(self._clock() - h.since_s, 1),
            free_bytes=[free_bytes(f) for f in self._folders],
        )
        return True

    def refuse(self) -> None:
        """Raise DiskFullJobError while a full disk holds robotd's jobs."""
        with self._lock:
            h = self._held
            if h is None:
                return
            h = replace(h)  # a copy: a cancel may change it meanwhile
        job = f"; job {h.job_id} is held and resumes then" if h.job_id is not None else ""
        if h.ended is not None:
            job = f"; job {h.job_id} {h.ended}, written then"
        if h.cancelled is not None:
            job = f"; job {h.cancelled} was cancelled while held"
        raise DiskFullJobError(
            f"disk full: robotd takes no new job until there is room "
            f"({ROOM_BYTES // 1024} kB free) on {self._where()}{job}: {h.reason}"
        )

    def _where(self) -> str:
        return " and ".join(dict.fromkeys(str(f) for f in self._folders))

    @property
    def status(self) -> dict[str, Any] | None:
        """What `status` says of it: the held job, why, for how long, the room it waits
        for, the held job cancelled meanwhile and whether the owed write is in; None when
        nothing is held."""
        with self._lock:
            h = self._held
            if h is None:
                return None
            h = replace(h)  # a copy: a cancel may change it meanwhile
        return {
            "job_id": h.job_id,
            "reason": h.reason,
            "held_s": round(self._clock() - h.since_s, 1),
            "folders": [str(f) for f in self._folders],
            "room_bytes": ROOM_BYTES,
            "cancelled_job_id": h.cancelled,
            "recorded": h.write is None,
        }


def held_reason(s: Any, job: Any, err: BaseException, held: bool) -> str:
    """Why job `job` (a robotd.jobs.Job) is held for a full disk, and that it resumes by
    itself; or, not `held`, why it failed (its tries are used up). `s`: the Settings."""
    what = str(err)
    if not held:
        return f"{what} (a full disk, on the last of {job.attempts} tries: jobs.max_attempts)"
    if isinstance(err, DiskFullError):
        return what  # the job store's words already name the disk and what to do
    return (
        f"{what}: free space on the disk holding {s.spool_dir} (`df -h {s.spool_dir}`); "
        f"robotd holds job {job.id}, its frames so far spooled, and resumes it by itself "
        "once there is room"
    )
