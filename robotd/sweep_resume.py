"""Resuming a sweep robotd was stopped under: reopen it from its spool, check that the
base's odometry carries on from its last spooled frame, and wait for the worker's answer
to the replayed frames before turning on.

`SweepResume` is robotd.sweep.Sweeps's part that does it, mixed into
robotd.executor.Executor.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import structlog

from hal.base import Base
from offload.spool import Spool
from robotd.base_link import odometry_gap
from robotd.errors import JobError
from robotd.jobs import Job
from robotd.offload_link import OffloadLink
from robotd.settings import Settings

log = structlog.get_logger("robotd.executor")


class SweepResume:
    """The resume checks of a sweep; robotd.executor.Executor sets these."""

    s: Settings
    base: Base
    link: OffloadLink

    if TYPE_CHECKING:
        # robotd.sweep.Sweeps's: a stop, cancel or safety fault, the watchdog fed
        def _check(self, job: Job) -> None: ...

    def _resume(self, job: Job, sweep_id: str, progress: dict[str, Any]) -> int:
        """Reopen a sweep robotd was stopped under, from its spool; returns the frames sent."""
        p = job.params
        # The spool, not the job row, is the truth: a frame is spooled (fsynced) before it
        # is sent, and the job row is updated just after.
        spool = Spool(self.s.spool_dir)
        if progress.get("ending") and not spool.has(sweep_id):
            # The spool goes (its sweep.json first) only when the worker's final answer has
            # come: robotd stopped after it and before the job's result was written.
            raise JobError(
                f"sweep {sweep_id}: robotd stopped after the worker answered the sweep's "
                "end and before its result was recorded; the result is lost"
                + (
                    f" (the worker stored {p.get('place')}/{p.get('visit')}: "
                    "`offload db` shows it; do not learn it again)"
                    if job.kind == "learn"
                    else " (sweep again)"
                )
            )
        # (a damaged file fails this job there, named, before anything is replayed)
        seqs = list(self.link.resume(sweep_id))
        if seqs != list(range(len(seqs))):
            raise JobError(f"sweep {sweep_id}: spooled frames {seqs} are not 0..n-1")
        progress["frames_sent"] = len(seqs)
        log.info("sweep_resumed", frames_spooled=len(seqs), frames=progress["frames_planned"])
        return len(seqs)

    def _odometry_gap(
        self, sweep_id: str, progress: dict[str, Any], order: list[int], step: float
    ) -> str | None:
        """Why the base's odometry does not carry on from the resumed sweep's spooled frames
        (robotd.base_link.odometry_gap), or None where it does or the frames are all taken:
        a sweep only ending turns no more."""
        if progress.get("ending"):
            return None
        h0, sent = float(progress["start_heading_deg"]), int(progress.get("frames_sent", 0))
        last: tuple[float, float, float] | None = None
        last_heading, what = h0, "its start"
        if sent:
            frame, _ = Spool(self.s.spool_dir).get(sweep_id, sent - 1)
            last, what = frame.odometry, f"frame {sent - 1}"
            last_heading = h0 + frame.heading_deg if last is None else last[2]
        then = h0 + order[sent] * step if sent < len(order) else None
        pose = self.base.status().pose
        gap = odometry_gap(
            (pose.x_mm, pose.y_mm, pose.heading_deg),
            last,
            last_heading,
            then,
            self.s.base.tolerance_deg,
            what,
        )
        if gap is not None:
            log.warning("sweep_odometry_jump", why=gap, frames_spooled=sent)
        return gap

    def _replay_answered(self, job: Job, sweep_id: str, sent: int) -> None:
        """Wait, the robot still, until the worker has answered the last of the `sent`
        frames a resumed sweep replayed; WorkerUnavailableError where it does not within the
        client's tries. Turning on at once took a frame more on every try of a job whose
        worker was still away (a lab's walk over a dropped Wi-Fi link: frames spooled 20,
        21, 22, 23 over four tries, the robot 10 deg further each time), frames the job
        then failed with; and a localise's replay may be safe already."""
        while self.link.decision_for(sweep_id, sent - 1, self.s.worker.reply_timeout_s) is None:
            self._check(job)  # a cancel or a stop while it waits; the watchdog fed
