"""The daemon: owns the devices, the job store and the executor, and runs the job loop.

`run_once()` is one iteration of the loop (claim the next job, run it, record the end), so
tests drive it without threads; `run()` repeats it until `shutdown()`. A job whose worker is
away waits, interrupted, and is tried again; within the wait the link is checked, to say why
(robotd.workercheck). Control requests come from the control server's threads through
`handle()`, which robotd.commands answers with `enqueue()`, `stop()` and `cancel()`. `stop`
bypasses the queue: from the calling thread it e-stops the base (which ends a turn in
progress in the loop thread) and sets the abort flag, so the running job ends as cancelled
and no further step starts.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from collections.abc import Callable
from typing import Any

import structlog

from hal.base import Base
from hal.camera import Camera
from robotd import commands
from robotd.abort import Abort, Aborted
from robotd.control import EventBus
from robotd.diskspace import cancel_refused
from robotd.errors import (
    DiskFullError,
    DiskFullJobError,
    JobEndedError,
    JobError,
    RobotdError,
    SafetyStopError,
    WorkerBusyError,
    WorkerUnavailableError,
)
from robotd.executor import Executor, OffloadLink
from robotd.held import DiskFull, held_reason
from robotd.jobs import Job, JobStore
from robotd.logs import job_summary
from robotd.settings import Settings
from robotd.spool_care import drop_orphan_spools, drop_spools
from robotd.unreachable import unavailable, why_unreachable, with_link
from vision.db_file import is_full

log = structlog.get_logger("robotd")


class Daemon:
    """robotd's core. Devices are connected by `start()` and released by `close()`."""

    def __init__(
        self,
        settings: Settings,
        store: JobStore,
        bus: EventBus,
        make_base: Callable[[], Base],
        camera: Camera,
        make_link: Callable[[], OffloadLink],
        heartbeat: Callable[..., None] = lambda grace_s=0.0: None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.s = settings
        self.store = store
        self.bus = bus
        self._make_base = make_base
        self.base = make_base()
        self._lock = threading.Lock()  # claim + current job, against a concurrent stop
        self.camera = camera
        self._make_link = make_link
        self.abort = Abort()
        self.link = self._new_link()
        self._shutdown = threading.Event()
        # ends the wait for the worker early: a shutdown, or a stop or cancel of the job
        self._wait_over = threading.Event()
        self._wake = threading.Event()  # set when a job is queued, so it starts at once
        self._clock = clock
        self._started = clock()
        self._current: Job | None = None
        # the job waiting for its worker between tries, for `status` to say why (or None)
        self._waiting: dict[str, Any] | None = None
        # a stop's cancel of the waiting jobs a full disk would not take: (ids, why), kept
        # here and written before any job is claimed, so nothing moves after the stop
        self._owed_stop: tuple[list[int], str] | None = None
        self.disk = DiskFull((settings.state_dir, settings.spool_dir), bus.publish, clock)
        self.executor = Executor(
            settings, self.base, camera, self.link, store, bus.publish, self.abort, heartbeat, clock
        )

    # --- lifecycle ------------------------------------------------------------------
    def start(self) -> list[Job]:
        """Connect the base (and stop it: nothing moves until a job says so), open the camera,
        and recover jobs a crash left running. Returns the recovered jobs."""
        info = self._connect_base()
        self.camera.open(timeout_s=self.s.camera.open_timeout_s)
        recovered = self.store.recover(self.s.jobs.on_interrupted, self.s.jobs.max_attempts)
        for j in recovered:
            if j.state == "failed" and j.sweep_id:
                # failed by on_interrupted = "fail": nothing will resume it, so its
                # spooled frames go, as those of any sweep that ends without success
                with contextlib.suppress(Exception):
                    self.link.abandon(j.sweep_id)
        orphans = drop_orphan_spools(self.s.spool_dir, self.store)
        log.info(
            "robotd_started",
            base=info.name,
            base_url=self.s.base.url,
            camera_url=self.s.camera.url,
            recovered=[j.id for j in recovered],
            orphan_spools_removed=orphans,
        )
        for j in recovered:
            self.bus.publish(
                "job_interrupted",
                job_id=j.id,
                state=j.state,
                frames_sent=j.progress.get("frames_sent", 0),
            )
        return recovered

    def _connect_base(self) -> Any:
        info = self.base.connect(timeout_s=self.s.base.connect_timeout_s)
        self.base.stop()  # nothing moves until a job says so
        return info

    def reopen_base(self) -> None:
        """Close the base and open a new session from `make_base` (motors stopped): after a
        link failure, or to put a sim robot down somewhere else."""
        log.info("base_reconnecting", base_url=self.s.base.url)
        with contextlib.suppress(Exception):
            self.base.close()
        self.base = self._make_base()
        self.executor.base = self.base
        self._connect_base()

    def _renew_link(self) -> None:
        # A client that gave up keeps counting its failures; start the next try afresh
        # (the spool is on disk, so nothing is lost with the old client).
        with contextlib.suppress(Exception):
            self.link.close()
        self.link = self._new_link()
        self.executor.link = self.link

    def _new_link(self) -> OffloadLink:
        link = self._make_link()
        # a stop or shutdown ends a wait for the worker at once, not after its retries
        # (reply_timeout_s x (retries + 1): 20 s by default, systemd's TimeoutStopSec)
        link.cancelled = self.abort.event.is_set
        return link

    def shutdown(self, reason: str = "shutdown") -> None:
        """Ask the loop to end; a running job is stopped and left to resume next start."""
        self._shutdown.set()
        self._wait_over.set()
        self._wake.set()
        self.abort.set(reason, resumable=True)
        with contextlib.suppress(Exception):
            self.base.emergency_stop()

    def close(self) -> None:
        for dev in (self.base, self.camera, self.link):
            with contextlib.suppress(Exception):
                dev.close()

    # --- the loop -------------------------------------------------------------------
    def run(self, heartbeat: Callable[..., None] = lambda grace_s=0.0: None) -> None:
        while not self._shutdown.is_set():
            heartbeat()
            if not self.run_once():
                self._wake.wait(self.s.jobs.poll_s)
                self._wake.clear()

    def run_once(self) -> bool:
        """Claim and run one job. Returns False when there was nothing to run (or a full
        disk holds the jobs: robotd.held)."""
        if self._shutdown.is_set() or not self.disk.clear():
            return False
        with self._lock:
            if not self._stop_written():
                return False
            try:
                job = self.store.claim_next()
            except DiskFullError as err:
                self.disk.hold(None, str(err), None)
                return False
            if job is None:
                return False
            self.abort.clear()
            self._current = job
        t0 = self._clock()
        ids = {"job_id": job.id, "job_kind": job.kind}
        if job.sweep_id:
            ids["sweep_id"] = job.sweep_id  # the one it is on (a lost base link starts anew)
        with structlog.contextvars.bound_contextvars(**ids):
            self.bus.publish("job_started", job=job.to_dict())
            try:
                state, result, error = self._execute(job)
                if state == "retry":
                    # said before the job stops being the current one: status said idle in
                    # between, while the store recorded the interruption
                    self._wait_over.clear()
                    if self._shutdown.is_set():  # set before the clear: not lost to it
                        self._wait_over.set()
                    self._waiting = self._waiting_entry(job, error)
            finally:
                with contextlib.suppress(Exception):
                    self.base.stop()
                self._current = None
            if state == "held":
                # the disk is full: the job resumes from its spool once there is room; the
                # client forgets the sweep it had open, as after a worker away
                self._renew_link()
                self.disk.hold(job.id, error or "", lambda: self.store.interrupt(job.id, error))
                return True
            try:
                self._record(job, state, result, error, t0)
            except DiskFullError as err:
                # the end is known, the disk would not take it: kept, and written once it does
                # (a worker-away retry, or a shutdown's cancel, is an interruption: it resumes)
                resumes = state == "retry" or self._shutdown.is_set()
                self.disk.hold(
                    job.id,
                    str(err),
                    lambda: self._record(job, state, result, error, t0),
                    ended=None if resumes else state,
                )
        return True

    def _record(
        self, job: Job, state: str, result: dict[str, Any] | None, error: str | None, t0: float
    ) -> None:
        """Write how `job` ended (or that it waits to resume) and say it. Raises
        DiskFullError, with nothing written, where the disk is full."""
        # Only a shutdown's abort leaves the job to resume: a stop or cancel before or
        # during it ends the job, or the robot moves again at the next start.
        stopping = self._shutdown.is_set() and self.abort.resumable
        if state == "retry" or (state == "cancelled" and stopping):
            # Shutting down (systemctl stop, reboot) or the network is gone: keep the
            # job and its spooled frames, to resume next start or after a pause. Not
            # job_finished: the job is not over, and robotctl goes on following it
            # (job_waiting) or says it resumes at the next start (job_interrupted).
            try:
                done = self.store.interrupt(job.id, error)
                job_summary(done, self._clock() - t0)
                if state == "retry":
                    self._wait_for_worker(done, error)
                else:
                    self.bus.publish(
                        "job_interrupted",
                        job_id=job.id,
                        state=done.state,
                        reason=error,
                        frames_sent=done.progress.get("frames_sent", 0),
                    )
            finally:
                self._waiting = None
            return
        done = self.store.finish(job.id, state, result, error)
        sweep_id = done.sweep_id  # the one it ended on: a lost base link starts anew
        if sweep_id:
            # Recorded: nothing will resume it. A succeeded sweep's spool was kept past
            # the worker's final (keep_final_spool) so that a crash before this line
            # resumes the sweep and asks the worker again rather than losing the result.
            with contextlib.suppress(Exception):
                self.link.abandon(sweep_id)
        job_summary(done, self._clock() - t0)
        self.bus.publish("job_finished", job=done.to_dict())

    def _wait_for_worker(self, job: Job, error: str | None) -> None:
        """Wait until `job`'s next try (its worker away), checking the link within the wait
        to say why; `_waiting` (status) is set from the failed try on and gains the check's
        reasons when they are in."""
        waiting = self._waiting
        assert waiting is not None, "set at the failed try (run_once)"
        wait_s = waiting["retry_wait_s"]
        why = why_unreachable(self.s, wait_s)
        if self._waiting is None:
            return  # stopped or cancelled during the check (`_end_wait`): nothing to try
        told = with_link(self.s, error or "", why)
        if error and told != error:
            job, error = self.store.note_error(job.id, told), told
            waiting = {**waiting, "reason": told}
        # what is left of the wait once the check is done (up to 2 s of it): a follower
        # says it as the time to the next try, as status says its retry_in_s
        left_s = round(max(0.0, waiting["retry_at_s"] - self._clock()), 1)
        log.warning(
            "job_waiting_for_worker",
            error=error,
            retry_after_s=left_s,
            retry_wait_s=wait_s,
            link=why,
        )
        self.bus.publish(
            "job_waiting",
            job_id=job.id,
            reason=error,
            link=why,
            retry_after_s=left_s,
            retry_wait_s=wait_s,
            attempt=job.attempts,
            max_attempts=self.s.jobs.max_attempts,
        )
        self._renew_link()
        if self._waiting is not None:  # not ended meanwhile by a stop or cancel
            self._waiting = {**waiting, "link": why, "checking": False}
        # the check was part of the wait
        self._wait_over.wait(max(0.0, waiting["retry_at_s"] - self._clock()))

    def _waiting_entry(self, job: Job, error: str | None) -> dict[str, Any]:
        """What `status` says of `job` waiting for its worker until its next try: from the
        failed try on, through the link check (up to 2 s, LINK_CHECK_S: `checking` until
        its reasons are in `link`), to the next try, `retry_wait_s` after the failed one
        (jobs.retry_after_s, growing by jobs.retry_backoff a try up to jobs.retry_max_s)."""
        wait_s = self.s.jobs.retry_wait_s(job.attempts)
        return {
            "job_id": job.id,
            "reason": error,
            "link": [],
            "attempt": job.attempts,
            "max_attempts": self.s.jobs.max_attempts,
            "retry_wait_s": wait_s,
            "retry_at_s": self._clock() + wait_s,
            "checking": True,
        }

    def _execute(self, job: Job) -> tuple[str, dict[str, Any] | None, str | None]:
        """Run `job`: (state, result, error), state "retry" when the worker is away."""
        try:
            return "succeeded", self.executor.run(job), None
        except Aborted as err:
            return "cancelled", None, self._cancelled(job, err.reason)
        except Exception as err:
            if self.abort.event.is_set():
                # A stop or shutdown interrupted a motion call (the base raises then), or
                # the wait for the worker's answer.
                return "cancelled", None, self._cancelled(job, self.abort.reason)
            if is_full(err):  # the job store's DiskFullError, a spool's ENOSPC ...
                # not the job's fault, and it clears: held to resume, up to its tries
                held = job.attempts < self.s.jobs.max_attempts and not self._shutdown.is_set()
                return ("held" if held else "failed"), None, held_reason(self.s, job, err, held)
            if isinstance(err, WorkerUnavailableError):  # or WorkerBusyError: a retry too
                retry = job.attempts < self.s.jobs.max_attempts and not self._shutdown.is_set()
                why = unavailable(self.s, err)
                if retry:
                    return "retry", None, why
                # A worker that answered `busy` to the end (its database locked) stored
                # nothing; one that did not answer may have, its answer lost.
                said = isinstance(err, WorkerBusyError)
                return "failed", None, why if said else self._sent_end(job, why, cancelled=False)
            if isinstance(err, SafetyStopError):
                return "failed", None, f"safety stop: {err}"
            if isinstance(err, RobotdError):
                # the user reads what went wrong; the log keeps which kind of error it was
                log.warning("job_error", error_type=type(err).__name__, error=str(err))
                return "failed", None, str(err)
            log.exception("job_crashed")  # a bug: record it, and the motors are stopped
            return "failed", None, f"internal error: {type(err).__name__}: {err}"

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
        with contextlib.suppress(JobError):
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

    # --- what the control commands do (robotd.commands) ------------------------------
    def handle(self, req: dict[str, Any]) -> dict[str, Any]:
        """Answer one control request (robotd.commands). Raises ValueError, JobError."""
        return commands.handle(self, req)

    @property
    def current(self) -> Job | None:
        """The running job as it was claimed (the store has its progress since)."""
        return self._current

    @property
    def waiting(self) -> dict[str, Any] | None:
        """The job waiting for its worker between two tries (`job_id`, `reason`, `link`,
        `attempt`, `max_attempts`, `retry_wait_s` (this wait, backed off), `retry_in_s`
        (what is left of it); `checking` while the link check that fills `link` runs), or
        None."""
        w = self._waiting
        if w is None:
            return None
        out = {k: v for k, v in w.items() if k != "retry_at_s"}
        out["retry_in_s"] = round(max(0.0, w["retry_at_s"] - self._clock()), 1)
        return out

    @property
    def uptime_s(self) -> float:
        return self._clock() - self._started

    def enqueue(self, kind: str, params: dict[str, Any]) -> Job:
        """Queue a job of checked `params`; an idle loop starts it at once. Raises
        DiskFullJobError while a full disk holds robotd's jobs (robotd.held)."""
        self.disk.refuse()
        job = self.store.enqueue(kind, params)
        self._wake.set()
        self.bus.publish("job_queued", job=job.to_dict())
        return job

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
            with contextlib.suppress(Exception):
                self.base.emergency_stop()
        if job.state == "cancelled":
            drop_spools(
                self.s.spool_dir, self.store, [job_id]
            )  # an interrupted sweep's frames, spooled for nothing
        return job, None

    def _cancel_held(self, job_id: int, why: str) -> None:
        """The held job `job_id` not to resume (robotd.held), unless it has ended."""
        with contextlib.suppress(JobEndedError):
            self.disk.cancel(job_id, lambda: self._end_cancelled(job_id, why))

    def _end_cancelled(self, job_id: int, why: str) -> None:
        """Write that the held job `job_id` was cancelled (robotd.held owes it until the
        disk takes it: raises DiskFullError, nothing written, till then), then drop its
        spooled frames and say it ended."""
        done = self.store.finish(job_id, "cancelled", None, why)
        drop_spools(self.s.spool_dir, self.store, [job_id])
        self.bus.publish("job_finished", job=done.to_dict())


__all__ = ["Daemon"]
