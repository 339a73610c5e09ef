"""robotctl's live view of a job: a progress bar while the robot turns (frames done, current
best place and its next-best/best ratio), then a table of the places' scores and the decision.
With --json: one object per decision, then one for the finished job. Where stdout is no
terminal (`robotctl sweep | tee log`), a whole line per frame instead of the live bar, and
no line wrapped at rich's 80-column fallback. On a narrow terminal the live line keeps the
job id, the frame count, the best place, its ratio and SAFE and the timer whole, and cuts
the free text (robotd.live_line).

A job whose offload worker is unreachable is not over: robotd keeps it (interrupted, its
frames spooled) and tries again (`job_waiting`), so robotctl says it waits and goes on
following it. Before that, while the worker does not answer within its link tries, robotd
sends no event: robotctl reads robotd's status about once a second and says what status
says (robotd.follow_quiet), then that the worker answers again. A job robotd leaves
because it is shutting down (`job_interrupted`) resumes at robotd's next start: robotctl
says so and exits 7.

A sweep resumed from its spool (after a worker away, or robotd's restart) has its frames
sent again, and their decisions come again: those shown before are not shown again, so its
count goes on from where it was rather than run from 1/N once more."""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

from rich.console import Console
from rich.markup import escape
from rich.progress import (
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    Task,
    TextColumn,
    TimeElapsedColumn,
)
from rich.table import Table
from rich.text import Text

from robotd.ctl_console import OutputConsole
from robotd.exit_codes import CANCELLED, FAILED, INTERRUPTED, NOT_SURE, OK, TIMEOUT
from robotd.follow_quiet import WorkerQuiet
from robotd.learn_told import told_before
from robotd.live_line import LiveLine, said
from robotd.status_view import fmt_ratio, fmt_score, guess, waiting_head, waiting_lines
from robotd.words import counted


def follow(
    args: argparse.Namespace,
    job: dict[str, Any],
    stream: Iterator[dict[str, Any] | None],
    deadline: float,
    resumes: bool = False,
    console: Console | None = None,
) -> int:
    """Show `job`'s events from `stream` until it ends or `deadline` (time.monotonic()),
    on `console` (default: plain_console()). `resumes`: the caller follows the job again
    once robotd is back (robotctl wait), so an interruption says robotctl waits rather than
    how to follow it later."""
    import time

    job_id = job["id"]
    progressed = job.get("progress") or {}
    # a job already under way (robotctl wait): its bar starts where the job is
    total = int(job["params"].get("frames") or progressed.get("frames_planned") or 0) or None
    console = console or plain_console()
    live = console.is_terminal and not console.is_dumb_terminal
    quiet = args.json
    shown = not quiet and job["kind"] != "rotate"
    # the piped line's columns (a whole line a frame, `_line`); a terminal gets LiveLine
    columns = (
        TextColumn("[bold]{task.description}"),
        MofNCompleteColumn(),
        TextColumn("{task.fields[best]}"),
        TimeElapsedColumn(),
    )
    progress = Progress(LiveLine(), console=console, transient=False, disable=not (shown and live))
    # piped, a localise's line is printed with each frame's decision (a learn's, which gets
    # none until its end, with each frame sent)
    piped_decisions = shown and not live and job["kind"] == "localise"
    # a job resumed from its spool (robotctl wait): the frames sent before are sent again,
    # and their decisions come again; piped, their lines restarted the count at 1/N
    replayed = int(progressed.get("frames_sent", 0))
    what = job["kind"] if job["kind"] != "learn" else f"learn {job['params'].get('place')}"
    task = progress.add_task(
        f"job {job_id} {what}",
        total=total,
        completed=progressed.get("frames_sent", 0),
        job=f"job {job_id}",
        note="",
        **said({}),
    )
    started = job.get("started_s")
    if started:  # a job under way (robotctl wait): its timer counts from the job's start
        progress.tasks[0].start_time = progress.get_time() - max(0.0, time.time() - started)
    decision: dict[str, Any] = {}
    finished: dict[str, Any] | None = None
    interrupted: dict[str, Any] | None = None
    # the newest decision shown, per sweep: a resumed sweep's decisions come again
    shown_upto: dict[str, int] = {}
    # the worker's silence, which no event says until the link's tries run out: read from
    # robotd's status and said in words (--json prints robotd's events alone, as before)
    socket = getattr(args, "socket", None)
    silence = WorkerQuiet(Path(socket) if socket and shown else None, job_id)

    def say(lines: list[str]) -> None:
        progress.update(task, note=silence.note)
        for line in lines:
            progress.console.print(f"[yellow]{escape(line)}[/]")

    with progress:
        try:
            for ev in stream:
                if time.monotonic() > deadline:
                    break
                say(silence.poll())
                if ev is None or _job_of(ev) != job_id:
                    continue
                kind = ev["event"]
                if kind == "sweep_started":
                    progress.update(task, total=ev["frames"], completed=ev.get("resumed_at", 0))
                elif kind == "frame":
                    if not piped_decisions:
                        progress.update(task, completed=ev["seq"] + 1)
                        if shown and not live:
                            console.print(_line(columns, progress.tasks[0]))
                elif kind == "decision":
                    decision = ev
                    if quiet:
                        print(json.dumps(ev), flush=True)
                    say(silence.answered())
                    sweep, n = str(ev.get("sweep_id")), int(ev.get("frame_count") or 0)
                    if n and n <= shown_upto.get(sweep, 0):
                        # a resumed sweep's frames' decisions, shown before: on, from there
                        continue
                    shown_upto[sweep] = n
                    progress.update(task, **said(ev))
                    done = n or int(progress.tasks[0].completed)
                    if piped_decisions and done > replayed:
                        # the frames it was made from, with its words: a line on each frame
                        # sent showed the decision of the frame before, which comes later
                        progress.update(task, completed=done)
                        console.print(_line(columns, progress.tasks[0]))
                elif kind == "job_waiting":
                    silence.waiting()
                    say([])
                    if quiet:
                        print(json.dumps(ev), flush=True)
                    else:
                        progress.console.print(waiting_line(job_id, ev))
                elif kind in (
                    "base_link_lost",
                    "sweep_restarted",
                    "sweep_odometry_restarted",
                    "camera_lost",
                    "job_held",
                ):
                    if kind in ("sweep_restarted", "sweep_odometry_restarted"):
                        replayed = 0  # a new sweep from its first frame: counted from 1
                    if quiet:
                        print(json.dumps(ev), flush=True)
                    else:
                        progress.console.print(device_line(job_id, ev))
                elif kind == "job_interrupted" and ev.get("state") == "interrupted":
                    interrupted = ev
                    break
                elif kind == "job_finished":
                    finished = ev["job"]
                    break
        finally:
            silence.close()
    if interrupted is not None:
        if quiet:
            print(json.dumps(interrupted), flush=True)
        else:
            reason = escape(str(interrupted.get("reason")))
            # a rotate has no frames: it resumes with what is left of its turn
            rest = (
                "with the rest of its turn"
                if job["kind"] == "rotate"
                else f"from its {counted(interrupted.get('frames_sent', 0), 'frame')}"
            )
            then = "robotctl waits for it" if resumes else f"robotctl wait {job_id} follows it then"
            console.print(
                f"[bold yellow]job {job_id} interrupted[/]: {reason}; robotd is stopping, and"
                f" the job resumes {rest} when robotd starts again ({then})"
            )
        return INTERRUPTED
    if finished is None:
        print(
            json.dumps({"ok": False, "code": "timeout", "job_id": job_id})
            if quiet
            else f"robotctl: timed out waiting for job {job_id}; it goes on (robotctl wait"
            f" {job_id} follows it again)"
        )
        return TIMEOUT
    return report(args, finished, decision, console)


def report(
    args: argparse.Namespace,
    job: dict[str, Any],
    decision: dict[str, Any],
    console: Console | None = None,
) -> int:
    """Show an ended `job` (its last live `decision`, where it was followed) and return
    robotctl's exit code for it."""
    if args.json:
        print(json.dumps({"event": "job_finished", "job": job}), flush=True)
    else:
        _report(console or plain_console(), job, decision)
    if job["state"] == "cancelled":
        return CANCELLED
    if job["state"] != "succeeded":
        return FAILED
    if job["kind"] == "localise":
        res = job.get("result") or {}
        d = res.get("decision") or decision
        sure_of_area = res.get("stop_on") == "area" and d.get("area_safe")
        return OK if _sure(d) or sure_of_area else NOT_SURE
    return OK


def plain_console() -> Console:
    """robotctl's console on stdout. Not a terminal (a pipe, a log file): rich would draw a
    live bar once, at the end, cut to the 80 columns it assumes, and wrap every other line
    there; so no line is wrapped there (soft_wrap), and a follower prints whole lines."""
    console = OutputConsole(stderr=False)  # a closed pipe raises BrokenPipeError (exit 141)
    console.soft_wrap = not (console.is_terminal and not console.is_dumb_terminal)
    return console


def _line(columns: tuple[ProgressColumn, ...], task: Task) -> Text:
    """The live bar's columns but the bar, as one line: what a log gets for each frame."""
    parts = [column.render(task) for column in columns]
    return Text("  ").join(part for part in parts if isinstance(part, Text) and part.plain)


def waiting_line(job_id: int, ev: dict[str, Any]) -> str:
    """What robotctl says while robotd waits for the offload worker to retry a job (a
    `job_waiting` event): status's words (robotd.status_view), the head in yellow."""
    lines = waiting_lines(
        job_id,
        ev.get("attempt"),
        ev.get("max_attempts"),
        ev.get("retry_after_s"),
        ev.get("reason"),
        ev.get("link") or [],
    )
    text, head = "\n".join(lines), waiting_head(job_id)
    return f"[yellow]{escape(head)}[/]{escape(text[len(head) :])}"


def device_line(job_id: int, ev: dict[str, Any]) -> str:
    """What robotctl says of a sweep whose base link went down (robotd.base_link), or whose
    camera stopped giving frames, or which a full disk holds (robotd.held), or which a
    resume starts again because the robot's odometry does not carry on its frames."""
    if ev["event"] == "job_held":
        return f"[yellow]job {job_id} held: the disk is full[/] ({escape(str(ev.get('reason')))})"
    if ev["event"] == "camera_lost":
        return (
            f"[yellow]job {job_id}: no frame from the camera[/] ({escape(str(ev.get('reason')))})"
            f"; the robot stands still and waits up to {ev.get('wait_s'):g} s for it"
        )
    if ev["event"] == "sweep_odometry_restarted":  # a resume whose robot moved meanwhile
        return (
            f"[yellow]job {job_id}: the sweep starts again from its first frame[/]"
            f" ({escape(str(ev.get('reason')))})"
        )
    if ev["event"] == "base_link_lost":
        return (
            f"[yellow]job {job_id}: the base link is down[/] ({escape(str(ev.get('reason')))});"
            f" robotd waits up to {ev.get('wait_s'):g} s for it"
        )
    return (
        f"[yellow]job {job_id}: the base link is back[/]: the sweep starts again from its "
        f"first frame (restart {ev.get('restarts')} of at most {ev.get('max_restarts')})"
    )


def _sure(d: dict[str, Any]) -> bool:
    """Whether a decision names its place with confidence (safe to act on)."""
    return bool(d.get("safe")) or d.get("status") == "confident"


def _job_of(ev: dict[str, Any]) -> int | None:
    if "job_id" in ev:
        return cast(int | None, ev["job_id"])
    job = ev.get("job")
    return job.get("id") if isinstance(job, dict) else None


def _camera(console: Console, stored: dict[str, Any]) -> None:
    """The camera's field of view the worker measured from a learn sweep, and a warning
    where the worker assumes another (vision.camera)."""
    measured, assumed = stored.get("camera_hfov_deg"), stored.get("assumed_hfov_deg")
    if measured is None:
        return
    adopted = stored.get("adopted_hfov_deg") is not None
    console.print(
        f"camera field of view measured from the sweep: {measured:.1f} deg"
        f"{'' if stored.get('camera_hfov_closed') else ' (the turn did not close: +-1.5 deg)'}"
        f", the worker assumes {assumed:.1f}"
        + (" (adopted now: the stored sweeps agree on it)" if adopted else "")
    )
    if stored.get("camera_differs"):
        console.print(
            f"[bold yellow]warning[/]: serve the worker with --config default+votes.hfov_deg="
            f"{measured:.1f} (or its configuration +votes.hfov_deg=...): the places taught "
            "are read at it, no need to teach them again"
        )


def _stopped(res: dict[str, Any], d: dict[str, Any]) -> str:
    if not res.get("stopped_early"):
        return ""
    if res.get("stop_on") == "area" and d.get("area_safe") and not d.get("safe"):
        return " (stopped early: sure of the area)"
    return " (stopped early)"


def _report(console: Console, job: dict[str, Any], last: dict[str, Any]) -> None:
    res = job.get("result") or {}
    if job["state"] != "succeeded":
        console.print(f"[bold red]job {job['id']} {job['state']}[/]: {job.get('error')}")
        return
    if job["kind"] == "rotate":
        console.print(f"turned {res.get('turned_deg')} deg, heading {res.get('heading_deg')} deg")
        return
    if job["kind"] == "learn":
        console.print(
            f"learnt {res.get('place')}/{res.get('visit')} from "
            f"{counted(res.get('frames', 0), 'frame')}"
        )
        _camera(console, res.get("stored") or {})
        told_before(console, res.get("place"), res.get("stored") or {})
        return
    d = res.get("decision") or last
    scores: dict[str, float] = d.get("scores") or {}
    total = sum(scores.values()) or 1.0
    t = Table("place", "score", "share", title="place scores")
    for place in sorted(scores, key=lambda k: -scores[k]):
        t.add_row(place, fmt_score(scores[place]), f"{100 * scores[place] / total:.1f}%")
    console.print(t)
    ratio = d.get("ratio")
    heading = d.get("heading_deg")
    # a place the robot is not sure of is said to be a guess: a lab must not act on it
    if _sure(d):
        said, sweep = f"{d.get('best_place')}[/] ({d.get('status')}, safe)", "the stored sweep"
    else:
        what = "unknown place" if d.get("status") == "unknown" else "not yet sure of the place"
        said = f"{what}[/] ({guess(d)}, not safe)"
        sweep = "the best guess's stored sweep"
    console.print(
        f"[bold]decision: {said}, ratio "
        f"{fmt_ratio(ratio)}, after {res.get('frames')} of "
        f"{res.get('frames_planned')} frames"
        f"{_stopped(res, d)}"
        + ("" if heading is None else f", heading {heading:.0f} deg vs {sweep}")
    )
    was = res.get("safe_part_way")
    if was and not _sure(d):
        console.print(
            f"{was.get('best_place')} was safe after "
            f"{counted(was.get('frame_count'), 'frame')}; the "
            "frames after weakened its lead, and the decision is the whole turn's"
        )
    if len(scores) == 1 and not _sure(d):
        # the worker decides nothing with confidence against one place (vision.decide)
        console.print(
            f"only one place is taught ({next(iter(scores))}): with no runner-up to compare"
            " it with, no sweep is told it with confidence; teach a second place"
        )
    if d.get("area"):
        ratio_a = d.get("area_ratio")
        console.print(
            f"area: {d['area']} ({'sure' if d.get('area_safe') else 'not sure'}; "
            f"best place outside it / best "
            f"{fmt_ratio(ratio_a)})"
        )
    agreement, view = d.get("agreement"), d.get("view_deg")
    if agreement is not None and view is not None:
        console.print(
            f"evidence: {100 * agreement:.0f}% of the best visit's matches agree on one "
            f"geometry, over {view:.0f} deg of the view"
        )
