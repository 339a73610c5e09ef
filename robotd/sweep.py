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
shares (`_check`, `_turn`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import cv2
import structlog

from hal.base import Base
from hal.camera import Camera, Frame
from offload.spool import Spool
from robotd.abort import Abort, Aborted
from robotd.base_link import await_link, check_link, lost_link, odometry_gap
from robotd.errors import HalError, HalTimeoutError, JobError, SafetyStopError
from robotd.headings import wrap_deg
from robotd.jobs import Job, JobStore
from robotd.offload_link import OffloadLink, as_dict
from robotd.order import sweep_order
from robotd.settings import Settings

log = structlog.get_logger("robotd.executor")

RETRY_GRAB_S = 0.25  # a grab's timeout while the sweep waits for a camera gone quiet


class Sweeps:
    """Runs sweep jobs; mixed into robotd.executor.Executor, which sets these."""

    s: Settings
    base: Base
    camera: Camera
    link: OffloadLink
    store: JobStore
    publish: Callable[..., None]
    abort: Abort
    heartbeat: Callable[..., None]
    clock: Callable[[], float]
    last_decision: dict[str, Any]
    camera_lost_since: float | None  # while a grab waits for a camera that gave no frame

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

    def _replay_answered(self, job: Job, sweep_id: str, sent: int) -> None:
        """Wait, the robot still, until the worker has answered the last of the `sent`
        frames a resumed sweep replayed; WorkerUnavailableError where it does not within the
        client's tries. Turning on at once took a frame more on every try of a job whose
        worker was still away (a lab's walk over a dropped Wi-Fi link: frames spooled 20,
        21, 22, 23 over four tries, the robot 10 deg further each time), frames the job
        then failed with; and a localise's replay may be safe already."""
        while self.link.decision_for(sweep_id, sent - 1, self.s.worker.reply_timeout_s) is None:
            self._check(job)  # a cancel or a stop while it waits; the watchdog fed

    def _stop_after_frames(self) -> None:
        try:
            self.base.stop()
        except HalError as err:
            why = lost_link(self.base, err)
            if why is None:
                raise
            # Every frame is taken: the sweep ends. The driver sent STOP as the link went.
            log.warning("sweep_end_base_link_down", why=why)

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
        keep = ("frames_planned", "coarse_deg", "link_restarts", "odometry_restarts")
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
        earliest safe one's frame count and place go in `progress` (safe_at)."""
        got = self.link.decisions(timeout_s=timeout_s) or []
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
