"""robotctl stop and robotctl cancel: what they end, and how, whatever the disk.

A mixin of robotd.daemon.Daemon, split out to keep each file about one thing; it runs on
the control server's threads, against the daemon's loop through its lock. `stop` ends the
running job (the abort flag, then an e-stop: a turn in progress ends at once) and cancels
every waiting one; `cancel` ends one job. Where a full disk refuses a stop's cancel, it is
owed: kept in memory (`stop_pending` says which jobs) and written before any job is
claimed (`_stop_written`), so nothing moves after the stop. A job held for a full disk
(robotd.held) is cancelled through the hold, in its words. A learn stopped or cancelled
once its end was sent says the worker may store it all the same (`_cancelled`).
"""

from __future__ import annotations

import dataclasses
from contextlib import suppress
from typing import TYPE_CHECKING, Any

import structlog

from robotd.diskspace import cancel_refused
from robotd.errors import DiskFullError, DiskFullJobError, JobEndedError, JobError
from robotd.spool_care import drop_spools

if TYPE_CHECKING:
    import threading

    from hal.base import Base
    from robotd.abort import Abort
    from robotd.control import EventBus
    from robotd.held import DiskFull
    from robotd.jobs import Job, JobStore
    from robotd.settings import Settings

log = structlog.get_logger("robotd")


class StopJobs:
    """Stop and cancel for the Daemon (uses its store, base, abort flag, lock and wait)."""

    # a stop's cancel of the waiting jobs a full disk would not take: (ids, why), kept
    # here and written before any job is claimed, so nothing moves after the stop
    _owed_stop: tuple[list[int], str] | None = None

    if TYPE_CHECKING:
        # What this mixin uses of Daemon, declared here: naming Daemon as the base for
        # type checking would make the two classes a cycle.
        s: Settings
        store: JobStore
        bus: EventBus
        base: Base
        abort: Abort
        disk: DiskFull
        _lock: threading.Lock
        _current: Job | None
        _waiting: dict[str, Any] | None
        _wait_over: threading.Event

    @property
    def stop_pending(self) -> tuple[list[int], str] | None:
        """The jobs a stop cancelled that the job store does not say so of yet (a full
        disk refused the write; robotd claims none of them) and the cancel's reason, or
        None."""
        owed = self._owed_stop
        return (list(owed[0]), owed[1]) if owed else None

    def _cancelled(self, job: Job, reason: str) -> str:
        """Why `job` was cancelled; for a learn stopped or cancelled once its end was sent,
        also that the worker may store the visit all the same (it was asked to; nothing
        tells it otherwise), and how to take it out, as the lab would otherwise think it
        untaught. A shutdown's abort resumes the job instead: `reason` alone."""
        if self.abort.resumable:
            return reason
        return self._sent_end(job, reason, cancelled=True)

    def _sent_end(self, job: Job, reason: str, cancelled: bool) -> str:
        """`reason` a learn ends with; where its end was sent, also that the worker may
        store the visit all the same (it was asked to; nothing tells it otherwise), and how
        to take it out: cancelled then, or failed with the worker unreachable (its answer
        lost on a dropped Wi-Fi link, a lab's walk found, though it had stored the visit)."""
        if job.kind != "learn":
            return reason
        with suppress(JobError):
            if not self.store.get(job.id).progress.get("ending"):
                return reason
        name = f"{job.params.get('place')}/{job.params.get('visit')}"
        how = (
            f"(`offload db stats` on the worker shows it; `offload db remove {name}` takes it out)"
        )
        if cancelled:
            return (
                f"{reason} after the sweep's end was sent: the worker may store {name} all "
                f"the same {how}"
            )
        return (
            f"{reason}. The sweep's end was sent before: the worker may have stored {name} "
            f"and its answer been lost; learn it again only if it did not {how}"
        )

    def stop(self) -> tuple[Job | None, list[int]]:
        """robotctl stop: end the running job (cancelled) and cancel every waiting one.
        Returns the job that was running, or None, and the ids of those cancelled."""
        # The flag first, then the e-stop: a turn in progress in the loop thread ends at
        # once (the base raises SafetyStopError there), and the job reads that as this stop
        # only with the flag already set; the other way round it was now and then recorded
        # as failed (a clean clone's e2e test, once). The flag again under the lock: a job
        # claimed meanwhile (a claim clears it) is stopped too.
        self.abort.set("stopped by robotctl stop")
        self.base.emergency_stop()
        # A job held for a full disk is no waiting job of the store's (it says running,
        # its interruption owed): cancelled as robotctl cancel does, or it resumed once the
        # disk had room and turned the robot after the stop.
        held: int | None = (self.disk.status or {}).get("job_id")
        if held is not None:
            self._cancel_held(held, "stopped by robotctl stop while held for a full disk")
        with self._lock:
            self.abort.set("stopped by robotctl stop")
            job = self._current
            # under the lock: no claim comes between the stop and the cancel of the rest
            cancelled, recorded = self._cancel_waiting("cancelled by robotctl stop", held)
            self._end_wait(cancelled)
        log.warning(
            "stop_requested",
            running_job=job.id if job else None,
            cancelled=cancelled,
            recorded=recorded,
        )
        self.bus.publish(
            "stopped", job_id=job.id if job else None, cancelled=cancelled, recorded=recorded
        )
        return job, cancelled

    def _cancel_waiting(self, why: str, held: int | None) -> tuple[list[int], bool]:
        """Cancel every waiting job for a stop, whatever the disk: the ids, and whether the
        job store has it yet. It needs no new space (robotd.jobs_file: the WAL is reused);
        where the disk refuses all the same, the cancelled sweeps' spooled frames go first
        (room, and nothing resumes them), and where it still refuses, the cancel is owed:
        kept in memory and written before any claim (`_stop_written`). The job `held`
        for a full disk is left out there: its cancel is robotd.held's, in its words."""
        try:
            cancelled = self.store.cancel_all_waiting(why)
        except DiskFullError as err:
            owed = self._owed_stop[0] if self._owed_stop else []
            waiting = self.store.list(limit=-1, states=("queued", "interrupted"))  # -1: all
            ids = sorted({*owed, *(j.id for j in waiting)} - {held})
            drop_spools(self.s.spool_dir, self.store, ids)
            self._owed_stop = (ids, why)
            if not self._stop_written():
                log.warning("stop_not_recorded", cancelled=ids, error=str(err))
                return ids, False
            return ids, True
        drop_spools(self.s.spool_dir, self.store, cancelled)
        return cancelled, True

    def _end_wait(self, cancelled: list[int]) -> None:
        """The wait for the worker ends where its job is among `cancelled`: status no longer
        says it waits to try again, and the loop goes on to the next job."""
        waiting = self._waiting
        if waiting is not None and waiting["job_id"] in cancelled:
            self._waiting = None
            self._wait_over.set()

    def _stop_written(self) -> bool:
        """Whether no stop's cancel is owed (`_cancel_waiting`): writes the owed one, True
        once it is in; False while the disk still refuses it. Under `_lock`."""
        if self._owed_stop is None:
            return True
        ids, why = self._owed_stop
        try:
            self.store.cancel_all_waiting(why, only=ids)
        except DiskFullError:
            return False
        self._owed_stop = None
        log.info("stop_recorded", cancelled=ids)
        return True

    def cancel(self, job_id: int) -> tuple[Job, bool | None]:
        """robotctl cancel: a waiting job is cancelled at once, the running one is stopped
        (a turn in progress ends at once; the job ends cancelled). A job held for a full
        disk (robotd.held), the robot still, ends cancelled and does not resume; where the
        job store cannot take that yet, robotd keeps it in memory and writes it once it
        can. Returns the job as robotd holds it and, for a held one, whether the job store
        says so yet (None for any other). Raises JobError for a job unknown or already
        finished."""
        why = "cancelled by robotctl cancel while held for a full disk"
        recorded = self.disk.cancel(job_id, lambda: self._end_cancelled(job_id, why))
        if recorded is not None:
            job = self.store.get(job_id)
            if not recorded:  # ended for its followers (robotctl sweep, wait) all the same
                job = dataclasses.replace(job, state="cancelled", error=why)
                self.bus.publish("job_finished", job=job.to_dict())
            return job, recorded
        try:
            job = self.store.cancel(job_id)
        except DiskFullError as err:
            # not "robotd resumes by itself": once there is room the job would run
            was = self.store.get(job_id).state
            what = f"job store {self.store.path}: {err.__cause__ or err}"
            raise DiskFullJobError(cancel_refused(job_id, was, self.store.path, what)) from err
        if job.state == "cancelled":
            self._end_wait([job_id])
        current = self._current
        if current is not None and current.id == job_id:
            self.abort.set("cancelled by robotctl cancel")
            # and a turn in progress ends now, as with stop, not at the next step: a
            # rotate 360 cancelled mid-turn turned all the way, then said cancelled. The
            # flag is set first, so the turn's SafetyStopError reads as this cancel.
            with suppress(Exception):
                self.base.emergency_stop()
        if job.state == "cancelled":
            drop_spools(
                self.s.spool_dir, self.store, [job_id]
            )  # an interrupted sweep's frames, spooled for nothing
        return job, None

    def _cancel_held(self, job_id: int, why: str) -> None:
        """The held job `job_id` not to resume (robotd.held), unless it has ended."""
        with suppress(JobEndedError):
            self.disk.cancel(job_id, lambda: self._end_cancelled(job_id, why))

    def _end_cancelled(self, job_id: int, why: str) -> None:
        """Write that the held job `job_id` was cancelled (robotd.held owes it until the
        disk takes it: raises DiskFullError, nothing written, till then), then drop its
        spooled frames and say it ended."""
        done = self.store.finish(job_id, "cancelled", None, why)
        drop_spools(self.s.spool_dir, self.store, [job_id])
        self.bus.publish("job_finished", job=done.to_dict())


__all__ = ["StopJobs"]
