"""The daemon: owns the devices, the job store and the executor, and answers control requests.

`run_once()` is one iteration of the loop (claim the next job, run it, record the end), so
tests drive it without threads; `run()` repeats it until `shutdown()`. Control requests come
from the control server's threads through `handle()`. `stop` bypasses the queue: from the
calling thread it e-stops the base (which ends a turn in progress in the loop thread) and
sets the abort flag, so the running job ends as cancelled and no further step starts.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from typing import Any

import structlog
from pydantic import ValidationError

from hal.base import Base
from hal.camera import Camera
from offload.spool import Spool
from robotd.control import EventBus
from robotd.errors import (
    HalError,
    JobError,
    RobotdError,
    SafetyStopError,
    WorkerBusyError,
    WorkerUnavailableError,
    field_errors,
)
from robotd.executor import Abort, Aborted, Executor, OffloadLink
from robotd.jobs import FINISHED, Job, JobStore
from robotd.settings import STOP_ON, Settings, SweepSection
from vision.names import NAME_RULE, check_name

log = structlog.get_logger("robotd")
# A base snapshot older than this means its link is down (ARCOS: a SIP every 100 ms).
STALE_STATUS_S = 2.0
SWEEP_OVERRIDES = ("frames", "step_deg", "coarse_deg")  # a sweep request's SweepSection keys
# A job waiting for its worker checks why the link failed within its wait: up to this long,
# and not at all in a wait shorter than MIN_LINK_CHECK_S (a connection takes a few ms)
LINK_CHECK_S = 2.0
MIN_LINK_CHECK_S = 0.2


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
        self._wake = threading.Event()  # set when a job is queued, so it starts at once
        self._clock = clock
        self._started = clock()
        self._current: Job | None = None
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
            if j.state == "failed" and "sweep_id" in j.params:
                # failed by on_interrupted = "fail": nothing will resume it, so its
                # spooled frames go, as those of any sweep that ends without success
                with contextlib.suppress(Exception):
                    self.link.abandon(j.params["sweep_id"])
        orphans = self._drop_orphan_spools()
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

    def _drop_orphan_spools(self) -> list[str]:
        """Remove the spooled sweeps no queued or interrupted job will resume (a crash
        between a job's end and its spool's removal leaves one); returns their ids.
        Anything in the spool not named like a sweep is not robotd's and is left."""
        try:
            spool = Spool(self.s.spool_dir)
            keep = self.store.unfinished_sweeps()
            orphans = [d for d in spool.folders() if d not in keep]
        except OSError as err:
            log.warning("spool_unreadable", spool_dir=str(self.s.spool_dir), error=str(err))
            return []
        for sweep_id in orphans:
            spool.drop(sweep_id)
        return orphans

    def _drop_spools(self, job_ids: list[int]) -> None:
        """Remove the spooled frames of sweeps just cancelled while not running (nothing
        will resume them). The loop's client does not hold them: only a running job's."""
        spool = Spool(self.s.spool_dir)
        for job_id in job_ids:
            with contextlib.suppress(JobError):
                sweep_id = self.store.get(job_id).params.get("sweep_id")
                if sweep_id:
                    spool.drop(sweep_id)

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
        """Claim and run one job. Returns False when there was nothing to run."""
        if self._shutdown.is_set():
            return False
        with self._lock:
            job = self.store.claim_next()
            if job is None:
                return False
            self.abort.clear()
            self._current = job
        t0 = self._clock()
        ids = {"job_id": job.id, "job_kind": job.kind}
        if "sweep_id" in job.params:
            ids["sweep_id"] = job.params["sweep_id"]
        with structlog.contextvars.bound_contextvars(**ids):
            self.bus.publish("job_started", job=job.to_dict())
            try:
                state, result, error = self._execute(job)
            finally:
                with contextlib.suppress(Exception):
                    self.base.stop()
                self._current = None
            sweep_id = job.params.get("sweep_id")
            # Only a shutdown's abort leaves the job to resume: a stop or cancel before or
            # during it ends the job, or the robot moves again at the next start.
            stopping = self._shutdown.is_set() and self.abort.resumable
            if state == "retry" or (state == "cancelled" and stopping):
                # Shutting down (systemctl stop, reboot) or the network is gone: keep the
                # job and its spooled frames, to resume next start or after a pause. Not
                # job_finished: the job is not over, and robotctl goes on following it
                # (job_waiting) or says it resumes at the next start (job_interrupted).
                done = self.store.interrupt(job.id, error)
                self._summary(done, self._clock() - t0)
                if state == "retry":
                    t_wait = self._clock()
                    why = self._why_unreachable(self.s.jobs.retry_after_s)
                    log.warning(
                        "job_waiting_for_worker",
                        error=error,
                        retry_after_s=self.s.jobs.retry_after_s,
                        link=why,
                    )
                    self.bus.publish(
                        "job_waiting",
                        job_id=job.id,
                        reason=error,
                        link=why,
                        retry_after_s=self.s.jobs.retry_after_s,
                        attempt=done.attempts,
                        max_attempts=self.s.jobs.max_attempts,
                    )
                    self._renew_link()
                    # the check was part of the wait
                    waited_s = self._clock() - t_wait
                    self._shutdown.wait(max(0.0, self.s.jobs.retry_after_s - waited_s))
                else:
                    self.bus.publish(
                        "job_interrupted",
                        job_id=job.id,
                        state=done.state,
                        reason=error,
                        frames_sent=done.progress.get("frames_sent", 0),
                    )
                return True
            done = self.store.finish(job.id, state, result, error)
            if sweep_id:
                # Recorded: nothing will resume it. A succeeded sweep's spool was kept past
                # the worker's final (keep_final_spool) so that a crash before this line
                # resumes the sweep and asks the worker again rather than losing the result.
                with contextlib.suppress(Exception):
                    self.link.abandon(sweep_id)
            self._summary(done, self._clock() - t0)
            self.bus.publish("job_finished", job=done.to_dict())
        return True

    def _execute(self, job: Job) -> tuple[str, dict[str, Any] | None, str | None]:
        """Run `job`: (state, result, error), state "retry" when the worker is away."""
        try:
            return "succeeded", self.executor.run(job), None
        except Aborted as err:
            return "cancelled", None, err.reason
        except Exception as err:
            if self.abort.event.is_set():
                # A stop or shutdown interrupted a motion call (the base raises then).
                return "cancelled", None, self.abort.reason
            if isinstance(err, WorkerUnavailableError):  # or WorkerBusyError: a retry too
                retry = job.attempts < self.s.jobs.max_attempts and not self._shutdown.is_set()
                return ("retry" if retry else "failed"), None, self._unavailable(err)
            if isinstance(err, SafetyStopError):
                return "failed", None, f"safety stop: {err}"
            if isinstance(err, RobotdError):
                return "failed", None, f"{type(err).__name__}: {err}"
            log.exception("job_crashed")  # a bug: record it, and the motors are stopped
            return "failed", None, f"internal error: {type(err).__name__}: {err}"

    def _unavailable(self, err: WorkerUnavailableError) -> str:
        if isinstance(err, WorkerBusyError):
            # It answered: its database was locked. The sweep is kept (spooled here, held
            # there), so the job is retried like one whose worker is away; no key hint.
            return f"offload worker busy: {err.reason}"
        if self.s.worker.insecure:
            return f"offload worker unavailable: {err}"
        # A CURVE key that does not match looks just like a worker that is down: the
        # handshake fails without a word to either side. This hint names the settings, so
        # it replaces the client's general one.
        return (
            f"offload worker unavailable: {err.reason}; is `offload serve` running there? "
            "If it is, check worker.server_public_key "
            f"({self.s.worker.server_public_key}) matches the worker's worker.key and that "
            "the worker authorises this robot's key (offload keys add)"
        )

    def _summary(self, job: Job, elapsed_s: float) -> None:
        r = job.result or {}
        d = r.get("decision") or {}
        fields = dict(
            state=job.state,
            elapsed_s=round(elapsed_s, 2),
            error=job.error,
            frames=r.get("frames"),
            frames_saved=r.get("frames_saved"),
            stopped_early=r.get("stopped_early"),
            best_place=d.get("best_place"),
            ratio=d.get("ratio"),
            status=d.get("status"),
            attempts=job.attempts,
            interruptions=job.interruptions,
        )
        log.info("job_summary", **{k: v for k, v in fields.items() if v is not None})

    # --- control requests -------------------------------------------------------------
    def handle(self, req: dict[str, Any]) -> dict[str, Any]:
        """Answer one control request (see robotd.control). Raises ValueError, JobError."""
        cmd = req["cmd"]
        fn = getattr(self, f"_cmd_{cmd}", None)
        if fn is None:
            raise ValueError(
                f"unknown command {cmd!r}: expected status, sweep, rotate, stop, jobs, job, "
                "cancel, logs, worker, subscribe"
            )
        return fn(req)

    def _cmd_stop(self, req: dict[str, Any]) -> dict[str, Any]:
        t0 = time.monotonic()
        # The e-stop first: a turn in progress in the loop thread ends at once (the base
        # raises SafetyStopError there), and the abort flag keeps the job from going on.
        self.base.emergency_stop()
        with self._lock:
            self.abort.set("stopped by robotctl stop")
            job = self._current
        cancelled = self.store.cancel_all_waiting("cancelled by robotctl stop")
        self._drop_spools(cancelled)
        log.warning("stop_requested", running_job=job.id if job else None, cancelled=cancelled)
        self.bus.publish("stopped", job_id=job.id if job else None, cancelled=cancelled)
        return {
            "stopped": True,
            "job_id": job.id if job else None,
            "cancelled": cancelled,
            "latency_ms": round((time.monotonic() - t0) * 1000, 1),
        }

    def _cmd_status(self, req: dict[str, Any]) -> dict[str, Any]:
        current = self._current
        job = None
        if current is not None:
            # fresh from the store: the claim-time copy has the progress it started with
            with contextlib.suppress(JobError):
                job = self.store.get(current.id)
        return {
            "state": "running" if current else "idle",
            "job": job.to_dict() if job else None,
            "queued": len(self.store.list(limit=1000, states=("queued", "interrupted"))),
            "uptime_s": round(self._clock() - self._started, 1),
            "base": self._base_status(),
            "camera": {"url": self.s.camera.url},
            "worker": {"endpoints": self.s.worker.endpoints, "insecure": self.s.worker.insecure},
            "last_decision": self.executor.last_decision or None,
        }

    def _base_status(self) -> dict[str, Any]:
        """The base's newest snapshot and how old it is: a base whose link is down keeps
        its last one (ARCOS sends a SIP every 100 ms), which must not read as healthy."""
        out: dict[str, Any] = {"url": self.s.base.url}
        try:
            st = self.base.status()
        except HalError as err:
            return {**out, "link": "down", "error": str(err)}
        age_s = max(0.0, time.monotonic() - st.stamp_s)
        return {
            **out,
            "link": "up" if age_s <= STALE_STATUS_S else "down",
            "status_age_s": round(age_s, 1),
            "heading_deg": round(st.pose.heading_deg, 2),
            "x_mm": round(st.pose.x_mm, 1),
            "y_mm": round(st.pose.y_mm, 1),
            "battery_v": st.battery_v,
            "moving": st.moving,
            "motors_enabled": st.motors_enabled,
            "safety_fault": st.safety_fault,
        }

    def _cmd_sweep(self, req: dict[str, Any]) -> dict[str, Any]:
        place, visit = req.get("place"), req.get("visit")
        params: dict[str, Any] = {"full": bool(req.get("full", False))}
        stop_on = req.get("stop_on")
        if stop_on is not None:
            if stop_on not in STOP_ON:
                raise ValueError(f"stop_on must be one of {list(STOP_ON)}, got {stop_on!r}")
            if place is not None:
                raise ValueError("stop_on is for localising; a learn sweep turns all the way")
            params["stop_on"] = stop_on
        if req.get("coarse_deg") is not None and place is not None:
            raise ValueError("coarse_deg is for localising; a learn sweep turns a step a time")
        # refused now, by name, not when the job runs
        params.update(self._sweep_overrides(req, learn=place is not None))
        if place is not None:
            # the worker's own rule for names (vision.names), so a learn it would refuse
            # after the robot turned all the way is refused before it moves
            params.update(
                place=_name(place, "place"),
                visit=_default_visit() if visit is None else _name(visit, "visit"),
            )
            kind = "learn"
        else:
            if visit is not None:
                raise ValueError("visit needs place (--learn PLACE --visit V)")
            kind = "localise"
        job = self.store.enqueue(kind, params)
        self._wake.set()
        self.bus.publish("job_queued", job=job.to_dict())
        return {"job": job.to_dict()}

    def _sweep_overrides(self, req: dict[str, Any], learn: bool) -> dict[str, Any]:
        """The request's frames, step_deg and coarse_deg, checked by the settings' own rule
        (SweepSection) over the sweep settings they override. Raises ValueError naming
        the field."""
        given = {k: req[k] for k in SWEEP_OVERRIDES if req.get(k) is not None}
        if not given:
            return {}
        merged: dict[str, Any] = {**self.s.sweep.model_dump(), **given}
        if learn:
            merged["coarse_deg"] = 0.0  # a learn goes a step at a time, whatever the setting
        # min_frames is where an early stop may begin, not a shortest sweep: a sweep of
        # fewer frames is allowed (it just never stops early)
        frames = merged["frames"]
        if isinstance(frames, (int, float)) and not isinstance(frames, bool) and frames >= 1:
            merged["min_frames"] = min(merged["min_frames"], int(frames))
        try:
            checked = SweepSection.model_validate(merged)
        except ValidationError as err:
            raise ValueError(f"sweep: {field_errors(err, plain=True)}") from None
        return {k: getattr(checked, k) for k in given}

    def _cmd_rotate(self, req: dict[str, Any]) -> dict[str, Any]:
        angle = float(req["angle_deg"])
        if not -360.0 <= angle <= 360.0:
            raise ValueError(f"angle_deg must be within [-360, 360], got {angle}")
        job = self.store.enqueue("rotate", {"angle_deg": angle})
        self._wake.set()
        self.bus.publish("job_queued", job=job.to_dict())
        return {"job": job.to_dict()}

    def _cmd_jobs(self, req: dict[str, Any]) -> dict[str, Any]:
        limit = int(req.get("limit", 20))
        return {"jobs": [j.to_dict() for j in self.store.list(limit=limit)]}

    def _cmd_job(self, req: dict[str, Any]) -> dict[str, Any]:
        return {"job": self.store.get(int(req["id"])).to_dict()}

    def _cmd_cancel(self, req: dict[str, Any]) -> dict[str, Any]:
        job_id = int(req["id"])
        job = self.store.cancel(job_id)
        current = self._current
        if current is not None and current.id == job_id:
            self.abort.set("cancelled by robotctl cancel")
        if job.state == "cancelled":
            self._drop_spools([job_id])  # an interrupted sweep's frames, spooled for nothing
        return {"job": job.to_dict()}

    def _cmd_logs(self, req: dict[str, Any]) -> dict[str, Any]:
        return {"lines": self.bus.recent(int(req.get("limit", 100)), event="log")}

    def _why_unreachable(self, budget_s: float) -> list[dict[str, Any]]:
        """Why each endpoint that did not answer did not (robotd.workercheck: a key not
        authorised, nothing listening ...), checked within the wait before a job's next
        try, for the lab to read in robotctl and the log instead of only "no answer";
        [] where the wait is too short to check, or the check itself failed (logged)."""
        if budget_s < MIN_LINK_CHECK_S:
            return []
        from robotd.workercheck import check_workers

        try:
            reports = check_workers(self.s, min(LINK_CHECK_S, budget_s))
        except RobotdError as err:  # a key file unreadable now: the job waits and retries
            log.warning("link_check_failed", error=str(err))
            return []
        return [{k: r[k] for k in ("endpoint", "kind", "error")} for r in reports if not r["ok"]]

    def _cmd_worker(self, req: dict[str, Any]) -> dict[str, Any]:
        """Ping each worker endpoint with a client of its own (robotd.workercheck): on the
        control server's thread, blocking up to the request's `timeout_s`; the loop's
        client is not thread-safe and is left alone."""
        from robotd.workercheck import check_workers

        endpoints = check_workers(self.s, float(req.get("timeout_s", 2.0)))
        return {"all_ok": all(e["ok"] for e in endpoints), "endpoints": endpoints}


def _name(value: Any, what: str) -> str:
    """`value` where it is a place or visit name the worker takes (vision.names' rule);
    ValueError naming it and the rule otherwise."""
    if not isinstance(value, str):
        raise ValueError(f"{what} must be a string ({NAME_RULE}), got {value!r}")
    return check_name(value, what)


def _default_visit() -> str:
    return time.strftime("%Y%m%dT%H%M%S", time.gmtime())


__all__ = ["FINISHED", "Daemon", "JobError"]
