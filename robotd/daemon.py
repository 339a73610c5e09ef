"""The daemon: owns the devices, the job store and the executor, and runs the job loop.

`run_once()` is one iteration of the loop (claim the next job, run it, record the end), so
tests drive it without threads; `run()` repeats it until `shutdown()`. A job whose worker is
away waits, interrupted, and is tried again; within the wait the link is checked, to say why
(robotd.workercheck). Control requests come from the control server's threads through
`handle()`, which robotd.commands answers with `enqueue()`, `stop()` and `cancel()`; the
last two are robotd.stop_jobs'. `stop` bypasses the queue: from the calling thread it sets
the abort flag and e-stops the base (which ends a turn in progress in the loop thread), so
the running job ends as cancelled and no further step starts.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from typing import Any

import structlog

from hal.base import Base
from hal.camera import Camera
from robotd import commands
from robotd.abort import Abort, Aborted
from robotd.base_connect import BaseConnector, waits_for
from robotd.control import EventBus
from robotd.errors import (
    DiskFullError,
    HalError,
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
from robotd.spool_care import drop_orphan_spools
from robotd.stop_jobs import StopJobs
from robotd.unreachable import unavailable, why_unreachable, with_link
from vision.db_file import is_full

log = structlog.get_logger("robotd")


class Daemon(StopJobs):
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
        # connects a base absent or silent at start once it answers (robotd.base_connect)
        self._connector: BaseConnector | None = None
        # the job waiting for its worker between tries, for `status` to say why (or None)
        self._waiting: dict[str, Any] | None = None
        self.disk = DiskFull((settings.state_dir, settings.spool_dir), bus.publish, clock)
        self.executor = Executor(
            settings, self.base, camera, self.link, store, bus.publish, self.abort, heartbeat, clock
        )

    # --- lifecycle ------------------------------------------------------------------
    def start(self) -> list[Job]:
        """Connect the base (and stop it: nothing moves until a job says so), open the camera,
        and recover jobs a crash left running. Returns the recovered jobs. A base absent or
        silent is connected later (robotd.base_connect); any other failure raises."""
        info = self._first_connect()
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
            base=info.name if info else None,
            base_url=self.s.base.url,
            base_not_connected=self.base_not_connected,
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

    def _first_connect(self) -> Any:
        """The base's info, or None where it is absent or silent: a BaseConnector then
        connects it once it answers (robotd.base_connect). Raises HalError otherwise."""
        try:
            return self._connect_base()
        except HalError as err:
            if not waits_for(self.base, err):
                raise
            self._connector = BaseConnector(
                self.s.base.url, self._late_connect, str(err), self._shutdown
            )
            self._connector.start()
            return None

    def _late_connect(self) -> None:
        # No stop() after it, as at start: a job waiting for the base (base.link_wait_s)
        # starts its turn once the link is up, and a STOP then would end that turn. The
        # driver sends zero velocity right after OPEN (hal.base.arcos): nothing moves.
        self.base.connect(timeout_s=self.s.base.connect_timeout_s)

    @property
    def base_not_connected(self) -> str | None:
        """Why the base has not been connected since start-up (absent or silent: robotd
        tries again, robotd.base_connect), or None once it has been."""
        return self._connector.why if self._connector else None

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
        self._shutdown.set()  # a base not connected yet is not tried again on a closed base
        for dev in (self.base, self.camera, self.link):
            with contextlib.suppress(Exception):
                dev.close()
        if self._connector is not None:
            self._connector.close()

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
            self._await_base(job)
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

    def _await_base(self, job: Job) -> None:
        """Where the base has not been connected since start-up, wait for it as after a
        lost link (robotd.base_connect); the executor's own checks read its status."""
        if self._connector is None:
            return

        def check() -> None:
            self.abort.check()
            if self.store.cancel_requested(job.id):
                raise Aborted("cancelled by robotctl cancel")
            self.executor.heartbeat()

        self._connector.wait(self.base, self.s.base.link_wait_s, check, self.bus.publish, job.id)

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


__all__ = ["Daemon"]
