"""A sweep's frames: grab one taken after the turn (waiting, the robot still, for a camera
that stops giving frames), encode it as JPEG and hand it to the offload client, and read
the worker's decisions that have come meanwhile.

`SweepFrames` is robotd.sweep.Sweeps's part that does it, mixed into
robotd.executor.Executor.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import cv2
import structlog

from hal.base import Base
from hal.camera import Camera, Frame
from robotd.base_link import check_link
from robotd.errors import HalError, HalTimeoutError
from robotd.headings import wrap_deg
from robotd.jobs import Job, JobStore
from robotd.offload_link import OffloadLink, as_dict
from robotd.settings import Settings

log = structlog.get_logger("robotd.executor")

RETRY_GRAB_S = 0.25  # a grab's timeout while the sweep waits for a camera gone quiet


class SweepFrames:
    """Takes and sends a sweep's frames; robotd.executor.Executor sets these."""

    s: Settings
    base: Base
    camera: Camera
    link: OffloadLink
    store: JobStore
    publish: Callable[..., None]
    clock: Callable[[], float]
    last_decision: dict[str, Any]
    camera_lost_since: float | None  # while a grab waits for a camera that gave no frame

    if TYPE_CHECKING:
        # robotd.sweep.Sweeps's: a stop, cancel or safety fault, the watchdog fed
        def _check(self, job: Job) -> None: ...

    def _grab_and_send(self, job: Job, sweep_id: str, seq: int, h0: float, losses: int) -> None:
        st = self.base.status()
        frame = self._grab(job, sweep_id, seq, st.stamp_s)
        check_link(self.base, losses)  # the link went while it waited: no heading to give
        ok, buf = cv2.imencode(
            ".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, self.s.camera.jpeg_quality]
        )
        if not ok:
            raise HalError(f"JPEG encoding failed for frame {seq}")
        heading = wrap_deg(st.pose.heading_deg - h0) % 360.0
        self.link.send_frame(
            sweep_id,
            seq,
            heading,
            (st.pose.x_mm, st.pose.y_mm, st.pose.heading_deg),
            buf.tobytes(),
            frame.width,
            frame.height,
            time.time(),
        )
        self.publish(
            "frame", job_id=job.id, sweep_id=sweep_id, seq=seq, heading_deg=round(heading, 2)
        )

    def _grab(self, job: Job, sweep_id: str, seq: int, not_before_s: float) -> Frame:
        """A frame taken after `not_before_s`; a camera that stops delivering (unplugged, its
        backend reopening it) is waited for up to camera.lost_wait_s, the robot still, the
        worker's replies read meanwhile (kept for `_drain`), as in a wait for the base."""
        c = self.s.camera
        started = self.clock()
        timeout_s = c.grab_timeout_s
        try:
            while True:
                try:
                    return self.camera.grab(timeout_s=timeout_s, not_before_s=not_before_s)
                except HalTimeoutError as err:
                    if not c.lost_wait_s:
                        raise
                    if self.clock() >= started + c.lost_wait_s:
                        raise HalTimeoutError(
                            f"{err}; no frame came within camera.lost_wait_s ({c.lost_wait_s:g} s)"
                        ) from err
                    if self.camera_lost_since is None:
                        log.warning(
                            "sweep_camera_lost", seq=seq, error=str(err), wait_s=c.lost_wait_s
                        )
                        self.publish(
                            "camera_lost", job_id=job.id, seq=seq, reason=str(err),
                            wait_s=c.lost_wait_s,
                        )  # fmt: skip
                        self.camera_lost_since = started  # for status (robotd.commands)
                        # shorter tries from here: a stop or cancel is seen between them
                        timeout_s = min(timeout_s, RETRY_GRAB_S)
                    self._check(job)
                    if seq:
                        self.link.decision_for(sweep_id, seq - 1, timeout_s=0.0)
        finally:
            self.camera_lost_since = None

    def _drain(
        self,
        job: Job,
        sweep_id: str,
        decision: dict[str, Any],
        timeout_s: float,
        progress: dict[str, Any],
    ) -> dict[str, Any]:
        """Read the decisions that have arrived; return the newest of `sweep_id`'s. The
        earliest safe one's frame count and place go in `progress` (safe_at), and what the
        link cost the sweep meanwhile (reconnects, frames_replayed) is added to it and
        recorded: the job's record, where a worker restarted mid-sweep shows."""
        got = self.link.decisions(timeout_s=timeout_s) or []
        costs = self.link.take_link_counts(sweep_id)
        for key, n in costs.items():
            progress[key] = int(progress.get(key, 0)) + n
        if costs:
            self.store.set_progress(job.id, progress)
        if not isinstance(got, (list, tuple)):
            got = [got]
        for d in got:
            dd = as_dict(d)
            if "frame_count" not in dd:
                continue  # a learn frame's "stored" answer carries no decision
            if dd.get("sweep_id", sweep_id) != sweep_id:
                continue  # the sweep a lost base link started anew: received, not read
            n = int(dd.get("frame_count", 0))
            if n >= int(decision.get("frame_count", 0)):
                decision = dd
            first = progress.get("safe_at")
            if dd.get("safe") and (first is None or n < first["frame_count"]):
                progress["safe_at"] = {"frame_count": n, "best_place": dd.get("best_place")}
            self.last_decision = dd
            self.publish("decision", job_id=job.id, **_brief(dd))
        return decision


def _brief(d: dict[str, Any]) -> dict[str, Any]:
    keys = (
        "sweep_id",
        "seq",
        "frame_count",
        "scores",
        "ranking",
        "best_place",
        "ratio",
        "status",
        "safe",
        "confidence",
        "heading_deg",
        "agreement",
        "view_deg",
        "area",
        "area_ratio",
        "area_safe",
        "timings_ms",
    )
    return {k: d.get(k) for k in keys if k in d}
