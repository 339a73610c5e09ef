"""A sweep's steps: turn by the step, let the robot settle, grab a frame taken after the
turn, encode it as JPEG and hand it to the offload client (which spools it durably, then
sends). Decisions are read between steps; a localise sweep stops as soon as the worker's
decision is ``safe`` (the worker owns the rule: its vision configuration's decide settings)
once ``sweep.min_frames`` frames are in, unless the job asks for the full turn. Learn sweeps
always take every frame.

Durable progress (frames spooled, the sweep's start heading) is written to the job store
after every frame, so a job cut short by a crash resumes from its last spooled frame: the
client replays the spool to the worker and the turn continues from the robot's odometry,
where that carries on from the last spooled frame; one that does not (the robot power-cycled
or moved by hand while robotd was down) starts the sweep again from its first frame, as a
base link lost under the sweep does (robotd.base_link). A camera that stops giving frames is
waited for, the robot still; while the robot's link is waited for, the worker's replies are
read (status would show it as not answering).

`Sweeps` is robotd.executor.Executor's part that runs them; it also has the steps a rotate
shares (`_check`, `_turn`). Taking a frame and reading the decisions is robotd.sweep_frames,
the checks of a resumed sweep robotd.sweep_resume.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import structlog

from hal.base import Base
from robotd.abort import Abort, Aborted
from robotd.base_link import await_link, check_link, lost_link
from robotd.errors import HalError, JobError, SafetyStopError
from robotd.headings import wrap_deg
from robotd.jobs import Job, JobStore
from robotd.offload_link import OffloadLink, as_dict
from robotd.order import sweep_order
from robotd.settings import Settings
from robotd.sweep_frames import SweepFrames
from robotd.sweep_resume import SweepResume

log = structlog.get_logger("robotd.executor")


class Sweeps(SweepFrames, SweepResume):
    """Runs sweep jobs; mixed into robotd.executor.Executor, which sets these."""

    s: Settings
    base: Base
    link: OffloadLink
    store: JobStore
    publish: Callable[..., None]
    abort: Abort
    heartbeat: Callable[..., None]
    clock: Callable[[], float]

    # --- steps ----------------------------------------------------------------------
    def _check(self, job: Job) -> None:
        self.abort.check()
        if self.store.cancel_requested(job.id):
            raise Aborted("cancelled by robotctl cancel")
        fault = self.base.status().safety_fault
        if fault:
            raise SafetyStopError(fault)
        self.heartbeat()

    def _turn(self, angle_deg: float) -> None:
        if abs(angle_deg) < 0.05:
            return
        self.base.rotate_by(
            angle_deg,
            timeout_s=self.s.base.rotate_timeout_s,
            tolerance_deg=self.s.base.tolerance_deg,
        )
        # A stop during the turn makes rotate_by return early; do not grab that frame.
        self.abort.check()

    def _sweep(self, job: Job) -> dict[str, Any]:
        p = job.params
        mode = job.kind
        # `is None`, not `or`: a 0 in the params is an error to show, not the setting
        step = float(self.s.sweep.step_deg if p.get("step_deg") is None else p["step_deg"])
        frames = int(self.s.sweep.frames if p.get("frames") is None else p["frames"])
        if frames < 1 or step <= 0:
            raise JobError(f"sweep of {frames} frames {step:g} deg apart: nothing to turn")
        early = mode == "localise" and self.s.sweep.early_stop and not p.get("full", False)
        stop_on = p.get("stop_on") or self.s.sweep.stop_on
        progress = dict(job.progress)
        resumed = "start_heading_deg" in progress
        # the sweep it is on: the params' one, or the one a lost base link started anew
        sweep_id: str = progress.get("sweep_id") or p["sweep_id"]
        progress["frames_planned"] = frames  # for a robotctl that follows it midway
        if mode == "localise" and not resumed:
            coarse = p.get("coarse_deg")
            progress["coarse_deg"] = float(self.s.sweep.coarse_deg if coarse is None else coarse)
        # the order it began with: a resumed sweep goes on in it whatever the settings now
        order = sweep_order(frames, step, float(progress.get("coarse_deg") or 0.0))
        t0 = self.clock()
        self._check(job)
        if not resumed:
            self._link_first(job)
        elif progress.get("link_lost"):
            # robotd stopped while the sweep waited for its base link: the odometry may count
            # from zero again, so its spooled frames do not join those to come
            sweep_id, progress = self._restart(job, sweep_id, progress, progress["link_lost"])
            resumed = False
        elif not progress.get("ending"):
            # robotd started with the robot away: its odometry is compared once it is back,
            # and before the replay is queued (the wait reads the worker's replies and drops
            # them, `_hear_worker`)
            self._link_first(job)
        sent = self._resume(job, sweep_id, progress) if resumed else 0
        gap = self._odometry_gap(sweep_id, progress, order, step) if resumed else None
        if gap is not None:
            sweep_id, progress = self._restart(job, sweep_id, progress, gap, odometry=True)
            sent, resumed = 0, False
        if sent and not progress.get("ending"):
            self._replay_answered(job, sweep_id, sent)
        while True:
            losses = self.base.link_losses()  # the frames before and after one do not join
            if sent == 0 and not resumed:
                self._hold_exposure(job.id)
                self.link.start_sweep(sweep_id, mode, p.get("place"), p.get("visit"))
                progress["start_heading_deg"] = self.base.status().pose.heading_deg
                self.store.set_progress(job.id, progress)
            self.publish(
                "sweep_started",
                job_id=job.id,
                sweep_id=sweep_id,
                mode=mode,
                frames=frames,
                step_deg=step,
                coarse_deg=progress.get("coarse_deg", 0.0),
                resumed_at=sent,
                place=p.get("place"),
                visit=p.get("visit"),
            )
            try:
                self._frames(job, sweep_id, progress, order, step, early, stop_on, losses)
                break
            except HalError as err:
                why = lost_link(self.base, err)
                if why is None or progress.get("ending"):
                    raise
                # recorded first: robotd stopped while it waits starts the sweep again too
                progress["link_lost"] = why
                self.store.set_progress(job.id, progress)
                sweep_id, progress = self._restart(job, sweep_id, progress, why)
                sent, resumed = 0, False
        self._stop_after_frames()
        # The worker may take a while (a learn end stores and prunes the visit): tell the
        # watchdog this wait is expected.
        w = self.s.worker
        self.heartbeat(grace_s=w.decision_timeout_s * (w.retries + 1) + 10.0)
        # From here the frames are all taken: a resume only ends the sweep. (The spool goes
        # once the job's result is recorded, or with the final for a client not keeping it.)
        progress["ending"] = True
        self.store.set_progress(job.id, progress)
        final = self.link.end_sweep(sweep_id, timeout_s=w.decision_timeout_s)
        final_d = as_dict(final)
        decision = self._drain(job, sweep_id, dict(progress.get("decision") or {}), 0.0, progress)
        done = int(progress.get("frames_sent", 0))
        result: dict[str, Any] = {
            "mode": mode,
            "sweep_id": sweep_id,
            "frames": done,
            "frames_planned": frames,
            "frames_saved": frames - done,
            "stopped_early": bool(progress.get("stopped_early", False)),
            "resumed": "start_heading_deg" in job.progress,
            "elapsed_s": round(self.clock() - t0, 2),
        }
        for k in ("link_restarts", "odometry_restarts", "odometry_restarted"):
            if progress.get(k):
                result[k] = progress[k]
        if mode == "localise":
            result["decision"] = final_d.get("decision", final_d) or decision
            result["stop_on"] = stop_on
            if progress.get("safe_at") and not result["decision"].get("safe"):
                # the whole turn's decision is not sure, though a frame's was: said, so a
                # lab is not left wondering at a SAFE line before an unknown place
                result["safe_part_way"] = progress["safe_at"]
        else:
            result["place"], result["visit"] = p.get("place"), p.get("visit")
            result["stored"] = final_d.get("visit", final_d)
        return result

    def _frames(
        self,
        job: Job,
        sweep_id: str,
        progress: dict[str, Any],
        order: list[int],
        step: float,
        early: bool,
        stop_on: str,
        losses: int,
    ) -> None:
        """Turn and take the sweep's frames from `progress`'s frames_sent on, until the last
        or an early stop; `progress` (kept in the job row) has the newest decision."""
        h0 = float(progress["start_heading_deg"])
        decision: dict[str, Any] = dict(progress.get("decision") or {})
        sent = int(progress.get("frames_sent", 0))
        # A sweep whose end had begun took every frame it was going to: resumed, it only
        # ends (its last stored decision may lag its last frame's, and would turn again).
        todo = range(0) if progress.get("ending") else range(sent, len(order))
        for seq in todo:
            if early and self._safe(decision, stop_on):
                progress["stopped_early"] = True
                break
            self._check(job)
            check_link(self.base, losses)
            # Turn to the frame's nominal heading from the odometry, so a resumed sweep
            # (or a turn that over- or undershot) does not accumulate error.
            now = self.base.status().pose.heading_deg
            self._turn(wrap_deg(h0 + order[seq] * step - now))
            decision = self._drain(job, sweep_id, decision, 0.0, progress)
            if early and self._safe(decision, stop_on):
                progress["stopped_early"] = True
                break
            if self.s.sweep.settle_s and self.abort.event.wait(self.s.sweep.settle_s):
                self.abort.check()
            self._grab_and_send(job, sweep_id, seq, h0, losses)
            progress.update(frames_sent=seq + 1, decision=decision)
            self.store.set_progress(job.id, progress)
            if early and seq + 1 >= self.s.sweep.min_frames:
                # Once a stop is possible, wait for this frame's decision before the next
                # turn: a turn made while the answer is already safe is a wasted frame.
                self.link.decision_for(sweep_id, seq, timeout_s=self.s.worker.reply_timeout_s)
            decision = self._drain(job, sweep_id, decision, 0.0, progress)
        progress["decision"] = decision

    def _stop_after_frames(self) -> None:
        try:
            self.base.stop()
        except HalError as err:
            why = lost_link(self.base, err)
            if why is None:
                raise
            # Every frame is taken: the sweep ends. The driver sent STOP as the link went.
            log.warning("sweep_end_base_link_down", why=why)

    def _hold_exposure(self, job_id: int) -> None:
        """Before a sweep's first frame, the robot still: a camera that locks its exposure
        for a sweep (v4l2 `exposure=lock`) settles and locks it now, so the sweep's frames
        share one exposure. A camera gone meanwhile is not this sweep's end: its first
        grab waits for it (`_grab`), on auto exposure."""
        try:
            self.camera.begin_sweep(timeout_s=self.s.camera.open_timeout_s)
        except HalError as err:
            log.warning("sweep_exposure_not_locked", job_id=job_id, error=str(err))

    def _link_first(self, job: Job) -> None:
        """A job about to move, whose base link is down and coming back, waits for it up to
        base.link_wait_s (nothing has turned: no frame to give up); HalError after that.
        A link that does not come back by itself fails at the job's first motion."""
        why = self.base.link_down()
        if why is not None and self.base.link_recovers() and self.s.base.link_wait_s:
            self._wait_out(job, why)

    def _restart(
        self, job: Job, sweep_id: str, progress: dict[str, Any], why: str, odometry: bool = False
    ) -> tuple[str, dict[str, Any]]:
        """Wait for the lost base link, then start the sweep again from its first frame
        under a new id (robotd.base_link); returns the new id and progress. The frames sent
        so far go, on the worker with the sweep it holds. With `odometry`, the link is up
        but the odometry does not continue the spooled frames (`_odometry_gap`): no wait,
        and not counted against base.link_restarts."""
        restarts = int(progress.get("link_restarts", 0))
        jumps = int(progress.get("odometry_restarts", 0))
        if not odometry:
            self._await_base(job, why, restarts)
        # numbered over both kinds: a sweep id the worker held answers with its old replies
        new = f"{job.params['sweep_id']}-{restarts + jumps + 1}"
        keep = (
            "frames_planned",
            "coarse_deg",
            "link_restarts",
            "odometry_restarts",
            "reconnects",  # what the worker link cost before the restart stays counted
            "frames_replayed",
        )
        progress = {k: progress[k] for k in keep if k in progress}
        progress.update(sweep_id=new)
        if odometry:
            progress.update(odometry_restarts=jumps + 1, odometry_restarted=why)
        else:
            progress.update(link_restarts=restarts + 1)
        # The new id is recorded first: a crash from here starts the new sweep afresh.
        self.store.set_progress(job.id, progress)
        self.link.abandon(sweep_id)
        if odometry:
            # its own event: robotctl's sweep_restarted line says the base link is back
            self.publish(
                "sweep_odometry_restarted", job_id=job.id, sweep_id=new, reason=why,
                restarts=jumps + 1,
            )  # fmt: skip
        else:
            self.publish(
                "sweep_restarted", job_id=job.id, sweep_id=new, reason=why,
                restarts=restarts + 1, max_restarts=self.s.base.link_restarts,
            )  # fmt: skip
        return new, progress

    def _await_base(self, job: Job, why: str, restarts: int) -> None:
        """Wait for a lost base link to come back (robotd.base_link); HalError where it does
        not within base.link_wait_s, or the sweep has started again as often as it may."""
        b = self.s.base
        if restarts >= b.link_restarts:
            times = "once" if restarts == 1 else f"{restarts} times"
            raise HalError(
                f"{why}; the sweep has started again {times} for a lost base link, as often "
                f"as base.link_restarts allows"
            )
        if not b.link_wait_s:
            raise HalError(f"{why}; the sweep does not wait for it (base.link_wait_s = 0)")
        self._wait_out(job, why)

    def _wait_out(self, job: Job, why: str) -> None:
        """Say the job waits for its base link, and wait up to base.link_wait_s."""
        wait_s = self.s.base.link_wait_s
        log.warning("base_link_wait", why=why, wait_s=wait_s)
        self.publish("base_link_lost", job_id=job.id, reason=why, wait_s=wait_s)

        def check() -> None:
            self._check(job)
            self._hear_worker()

        if not await_link(self.base, wait_s, check, self.clock):
            raise HalError(f"{why}; it did not come back within {wait_s:g} s (base.link_wait_s)")

    def _hear_worker(self) -> None:
        """Read the worker's replies that came while the job waits for its base: the client
        reads only when it is called, and replies left in its socket showed status a worker
        that had answered as one not answering (`NO ANSWER ... for 9 s`, then `answers
        again`). Dropped: the wait comes before a sweep's first frame, or before it starts
        again from it, so they are the replies of frames given up."""
        if self.link.waiting() is not None:
            self.link.decisions(timeout_s=0.0)

    def _safe(self, decision: dict[str, Any], stop_on: str) -> bool:
        if not decision or int(decision.get("frame_count", 0)) < self.s.sweep.min_frames:
            return False
        if stop_on == "area" and decision.get("area_safe"):
            return True
        if self.s.sweep.require_safe:
            return bool(decision.get("safe"))
        return decision.get("status") == "confident"
