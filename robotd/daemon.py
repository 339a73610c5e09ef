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

from hal.base import Base
from hal.camera import Camera
from robotd.control import EventBus
from robotd.errors import JobError, RobotdError, SafetyStopError, WorkerUnavailableError
from robotd.executor import Abort, Aborted, Executor, OffloadLink
from robotd.jobs import FINISHED, Job, JobStore
from robotd.order import sweep_order
from robotd.settings import STOP_ON, Settings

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
        self.link = make_link()
        self.abort = Abort()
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
        recovered = self.store.recover(self.s.jobs.on_interrupted)
        log.info(
            "robotd_started",
            base=info.name,
            base_url=self.s.base.url,
            camera_url=self.s.camera.url,
            recovered=[j.id for j in recovered],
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
        self.link = self._make_link()
        self.executor.link = self.link

    def shutdown(self, reason: str = "shutdown") -> None:
        """Ask the loop to end; a running job is stopped and left to resume next start."""
        self._shutdown.set()
        self._wake.set()
        self.abort.set(reason)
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
            if state == "retry" or (state == "cancelled" and self._shutdown.is_set()):
                # Shutting down (systemctl stop, reboot) or the network is gone: keep the
                # job and its spooled frames, to resume next start or after a pause.
                done = self.store.interrupt(job.id, error)
                if state == "retry":
                    log.warning(
                        "job_waiting_for_worker",
                        error=error,
                        retry_after_s=self.s.jobs.retry_after_s,
                    )
                    self._renew_link()
                    self._shutdown.wait(self.s.jobs.retry_after_s)
            else:
                done = self.store.finish(job.id, state, result, error)
                if state != "succeeded" and sweep_id:
                    with contextlib.suppress(Exception):
                        self.link.abandon(sweep_id)  # nothing will resume it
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
            if isinstance(err, WorkerUnavailableError):
                retry = job.attempts < self.s.jobs.max_attempts and not self._shutdown.is_set()
                return ("retry" if retry else "failed"), None, f"offload worker unavailable: {err}"
            if isinstance(err, SafetyStopError):
                return "failed", None, f"safety stop: {err}"
            if isinstance(err, RobotdError):
                return "failed", None, f"{type(err).__name__}: {err}"
            log.exception("job_crashed")  # a bug: record it, and the motors are stopped
            return "failed", None, f"internal error: {type(err).__name__}: {err}"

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
                "cancel, logs, subscribe"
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
        log.warning("stop_requested", running_job=job.id if job else None, cancelled=cancelled)
        self.bus.publish("stopped", job_id=job.id if job else None, cancelled=cancelled)
        return {
            "stopped": True,
            "job_id": job.id if job else None,
            "cancelled": cancelled,
            "latency_ms": round((time.monotonic() - t0) * 1000, 1),
        }

    def _cmd_status(self, req: dict[str, Any]) -> dict[str, Any]:
        st = self.base.status()
        job = self._current
        return {
            "state": "running" if job else "idle",
            "job": job.to_dict() if job else None,
            "queued": len(self.store.list(limit=1000, states=("queued", "interrupted"))),
            "uptime_s": round(self._clock() - self._started, 1),
            "base": {
                "url": self.s.base.url,
                "heading_deg": round(st.pose.heading_deg, 2),
                "x_mm": round(st.pose.x_mm, 1),
                "y_mm": round(st.pose.y_mm, 1),
                "battery_v": st.battery_v,
                "moving": st.moving,
                "motors_enabled": st.motors_enabled,
                "safety_fault": st.safety_fault,
            },
            "camera": {"url": self.s.camera.url},
            "worker": {"endpoints": self.s.worker.endpoints, "insecure": self.s.worker.insecure},
            "last_decision": self.executor.last_decision or None,
        }

    def _cmd_sweep(self, req: dict[str, Any]) -> dict[str, Any]:
        place, visit = req.get("place"), req.get("visit")
        params: dict[str, Any] = {"full": bool(req.get("full", False))}
        for key in ("frames", "step_deg"):
            if req.get(key) is not None:
                params[key] = req[key]
        stop_on = req.get("stop_on")
        if stop_on is not None:
            if stop_on not in STOP_ON:
                raise ValueError(f"stop_on must be one of {list(STOP_ON)}, got {stop_on!r}")
            if place is not None:
                raise ValueError("stop_on is for localising; a learn sweep turns all the way")
            params["stop_on"] = stop_on
        coarse = req.get("coarse_deg")
        if coarse is not None:
            if place is not None:
                raise ValueError("coarse_deg is for localising; a learn sweep turns a step a time")
            coarse = float(coarse)
            if not 0.0 <= coarse < 360.0:
                raise ValueError(f"coarse_deg must be within [0, 360), got {coarse:g}")
            # refused now, by name, not when the job runs
            sweep_order(
                int(params.get("frames") or self.s.sweep.frames),
                float(params.get("step_deg") or self.s.sweep.step_deg),
                coarse,
            )
            params["coarse_deg"] = coarse
        if place is not None:
            if not isinstance(place, str) or not place:
                raise ValueError("place must be a non-empty string")
            params.update(place=place, visit=str(visit) if visit else _default_visit())
            kind = "learn"
        else:
            if visit is not None:
                raise ValueError("visit needs place (--learn PLACE --visit V)")
            kind = "localise"
        job = self.store.enqueue(kind, params)
        self._wake.set()
        self.bus.publish("job_queued", job=job.to_dict())
        return {"job": job.to_dict()}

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
        return {"job": job.to_dict()}

    def _cmd_logs(self, req: dict[str, Any]) -> dict[str, Any]:
        return {"lines": self.bus.recent(int(req.get("limit", 100)), event="log")}


def _default_visit() -> str:
    return time.strftime("%Y%m%dT%H%M%S", time.gmtime())


__all__ = ["FINISHED", "Daemon", "JobError"]
