"""The executor: runs one claimed job on the base, the camera and the offload link: a
sweep (robotd.sweep) or a rotate. Motion stops on e-stop, stall or bumper (the base raises
SafetyStopError), on ``robotctl stop`` (the abort event) and at the end; the daemon also
stops it on any error. A rotate keeps its start heading in the job store, so a resumed one
turns only what is left, and the turn made once it is made, so a crash before its result
is recorded turns nothing again.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import structlog

from hal.base import Base
from hal.camera import Camera
from robotd.abort import Abort
from robotd.errors import JobError
from robotd.headings import turned_deg, turned_so_far_deg
from robotd.jobs import Job, JobStore
from robotd.offload_link import OffloadLink
from robotd.settings import Settings
from robotd.sweep import Sweeps

log = structlog.get_logger("robotd.executor")


class Executor(Sweeps):
    """Runs jobs. `publish(event, **fields)` feeds the event stream; `heartbeat()` is called
    between steps (the systemd watchdog)."""

    def __init__(
        self,
        settings: Settings,
        base: Base,
        camera: Camera,
        link: OffloadLink,
        store: JobStore,
        publish: Callable[..., None],
        abort: Abort,
        heartbeat: Callable[..., None] = lambda grace_s=0.0: None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.s = settings
        self.base = base
        self.camera = camera
        self.link = link
        self.store = store
        self.publish = publish
        self.abort = abort
        self.heartbeat = heartbeat
        self.clock = clock
        self.last_decision: dict[str, Any] = {}
        self.camera_lost_since: float | None = None

    def run(self, job: Job) -> dict[str, Any]:
        """Run `job` to its end and return its result. Raises Aborted, SafetyStopError,
        HalError, OffloadError; the caller stops the motors and records the failure."""
        if job.kind == "rotate":
            return self._rotate(job)
        if job.kind in ("learn", "localise"):
            return self._sweep(job)
        raise JobError(f"unknown job kind {job.kind!r}")

    def _rotate(self, job: Job) -> dict[str, Any]:
        angle = float(job.params["angle_deg"])
        self._check(job)
        progress = dict(job.progress)
        if "turned_deg" in progress:
            # the turn was made before a crash or shutdown: its result only was not recorded
            log.info("rotate_already_made", turned_deg=progress["turned_deg"])
            return {"angle_deg": angle, "turned_deg": progress["turned_deg"],
                    "heading_deg": progress["heading_deg"]}  # fmt: skip
        self._link_first(job)
        now = self.base.status().pose.heading_deg
        if "start_heading_deg" in progress:
            # resumed: only what is left of the turn, from the odometry (as a sweep does)
            before = float(progress["start_heading_deg"])
            done = turned_so_far_deg(angle, now - before)
            log.info("rotate_resumed", turned_deg=round(done, 2), left_deg=round(angle - done, 2))
        else:
            before, done = now, 0.0
            self.store.set_progress(job.id, {"start_heading_deg": before})
        self._turn(angle - done)
        after = self.base.status().pose
        result = {
            "angle_deg": angle,
            "turned_deg": round(turned_deg(angle, after.heading_deg - before), 2),
            "heading_deg": round(after.heading_deg, 2),
        }
        self.store.set_progress(job.id, {"start_heading_deg": before, **result})
        return result


__all__ = ["Executor", "OffloadLink"]
