"""`robotctl status` in words (robotd.commands' status reply), and the mark of a job cut
short that `status` and `jobs` show. A line says what is wrong where something is: a base
link down and since when, a worker that has not answered the running job for a while."""

from __future__ import annotations

import re
import time
from typing import Any

from robotd.words import counted

# A worker answers a frame in well under a second (docs/bench.md): this long is news.
QUIET_WORKER_S = 2.0


def status_lines(r: dict[str, Any]) -> list[str]:
    """`robotctl status` in words: robotd, its job (and one waiting for its worker), the
    base, the camera, the worker and the last decision."""
    out: list[str] = []
    b = r["base"]
    job = r.get("job")
    out.append(f"robotd: {r['state']}, up {r['uptime_s']:.0f} s, {r['queued']} queued")
    if job:
        out.append(
            f"job {job['id']} {job['kind']}"
            f" ({counted(job['progress'].get('frames_sent', 0), 'frame')}"
            f"{', ' + again if (again := resumed(job)) else ''})"
        )
    w = r.get("waiting")
    if w:
        out += waiting_lines(
            w["job_id"],
            w["attempt"],
            w["max_attempts"],
            w["retry_in_s"],
            w["reason"],
            w.get("link") or [],
        )
    if r.get("disk_full"):
        out.append(held_line(r["disk_full"]))
    pending = r.get("stop_pending")
    if pending:  # a stop's cancel robotd holds in memory until the disk takes it
        ids = ", ".join(map(str, pending["job_ids"]))
        out.append(
            f"jobs {ids} cancelled by robotctl stop (not yet written: the disk is full):"
            " robotd claims none of them"
        )
    out.append(base_line(b))
    out.append(camera_line(r["camera"]))
    out.append(worker_line(r["worker"]))
    d = r.get("last_decision")
    if d:
        out.append(decision_line(d, running=job is not None and job["id"] == d.get("job_id")))
    return out


def held_line(h: dict[str, Any]) -> str:
    """A full disk holding robotd's jobs (robotd.held), as `status` says it."""
    job = f"job {h['job_id']} held, " if h.get("job_id") is not None else ""
    return (
        f"DISK FULL for {h['held_s']:.0f} s: {job}no new job until {h['room_bytes'] // 1024}"
        f" kB are free on {' and '.join(dict.fromkeys(h['folders']))}: {h['reason']}"
    )


def decision_line(d: dict[str, Any], running: bool) -> str:
    """`status`'s last decision: a finished sweep's final one (its whole turn's), else the
    running sweep's newest, in `jobs`' words, with the job it came from."""
    of = f"job {d['job_id']}" if d.get("job_id") is not None else "a sweep"
    return (
        f"last decision: {outcome('localise', {'decision': d})}, ratio"
        f" {fmt_ratio(d.get('ratio'))}, after {counted(d.get('frame_count') or 0, 'frame')}"
        f" ({of}{', running' if running else ''})"
    )


def worker_line(w: dict[str, Any]) -> str:
    """The worker's line of `status`: where a running job's requests have waited for an
    answer longer than a working worker takes, how long, and the tries left."""
    line = f"worker: {', '.join(w['endpoints'])}{' (INSECURE)' if w['insecure'] else ''}"
    said = worker_quiet(w.get("unanswered"))
    return f"{line}; {said}" if said else line


def worker_quiet(u: dict[str, Any] | None) -> str:
    """What status (and a follower of the job, robotd.follow_quiet) says of a worker that
    has not answered the running job for QUIET_WORKER_S or more (`worker.unanswered`);
    "" before then. The count is of the requests (frames, a sweep's end) not answered yet:
    those sent, at most worker.max_in_flight, and those queued behind them (the next frame;
    after a reconnect or a resume, the spooled frames sent again), so it may exceed
    max_in_flight. The try is the link's (worker.retries + 1 a job's attempt), not the
    job's attempt (jobs.max_attempts, `waiting_lines`)."""
    if not u or u["silent_s"] < QUIET_WORKER_S:
        return ""
    if u["end"] and not u["failed_tries"]:
        return f"the sweep's end sent {u['silent_s']:.0f} s ago, the worker on it"
    hs = u.get("handshake_s")
    if hs is not None and hs >= QUIET_WORKER_S:  # not up yet: no answer could have come
        return (
            f"NO ANSWER from {u['endpoint']} for {u['silent_s']:.0f} s: the connection's"
            f" CURVE handshake under way for {hs:.0f} s (a slow link, a path that passes"
            " nothing on, or a worker stopped; not the keys; link try"
            f" {u['failed_tries'] + 1} of {u['tries']})"
        )
    return (
        f"NO ANSWER from {u['endpoint']} for {u['silent_s']:.0f} s"
        f" ({counted(u['unanswered'], 'request')} unanswered, sent or queued to send; link try"
        f" {u['failed_tries'] + 1} of {u['tries']}, then the job waits for the worker)"
    )


def camera_line(c: dict[str, Any]) -> str:
    """The camera's line of `status`: one a sweep waits for says so."""
    if c.get("no_frame_s") is None:
        return f"camera: {c['url']}"
    return (
        f"camera: {c['url']} NO FRAME for {c['no_frame_s']:.0f} s (the sweep waits up to"
        f" {c['wait_s']:g} s for it, the robot still)"
    )


def base_line(b: dict[str, Any]) -> str:
    """The base's line of `status`: a link that is down says so, and since when, rather
    than show its last pose and battery as if they were now; motors off say so."""
    if "heading_deg" not in b:  # no snapshot at all
        if b.get("connected") is False:  # never connected since robotd started
            why = str(b.get("error") or "").removeprefix("not connected: ")
            return f"base: {b['url']} NOT CONNECTED: {why}"
        return f"base: {b['url']} link down: {b.get('error')}"
    age = b.get("status_age_s")
    # motors off (the MOTORS button, the power switch) is no fault, but no turn can start
    # while it lasts: said here, not only in the JSON
    motors = ", motors OFF" if b.get("motors_enabled") is False else ""
    line = (
        f"heading {b['heading_deg']:.1f} deg, battery {b['battery_v']} V,"
        f" {'moving' if b['moving'] else 'still'}{motors}, fault: {b['safety_fault'] or 'none'}"
    )
    if b.get("link", "up") == "down":
        why = f" ({b['error']})" if b.get("error") else ""
        return f"base: {b['url']} LINK DOWN{why}: no status for {age} s (as of then: {line})"
    return f"base: {b['url']} {line}"


def outcome(kind: str, result: dict[str, Any]) -> str:
    """A finished job's result in a few words, for `robotctl jobs`: the place a localise
    named and how sure, the visit a learn stored (and the place it looked like), the turn
    a rotate made; "" for a job with no result."""
    if kind == "localise" and result.get("decision"):
        d = result["decision"]
        # an unknown place is the answer, its best guess no more ("kitchen (unknown)" read
        # as kitchen); a sweep stopped on its area (--stop-on area) is sure of that
        said = (
            f"{d.get('best_place')} ({d.get('status')})"
            if d.get("status") == "confident"
            else f"{d.get('status')} ({guess(d)})"
        )
        return said + (f", area {d['area']} sure" if d.get("area") and d.get("area_safe") else "")
    if kind == "learn" and result.get("stored") is not None:
        other = (result["stored"] or {}).get("lookalike")
        return f"stored{f', looks like {other}' if other else ''}"
    if kind == "rotate" and result.get("turned_deg") is not None:
        return f"turned {result['turned_deg']:+.1f} deg"
    return ""


def guess(d: dict[str, Any]) -> str:
    """A decision's best guess in words: "best guess kitchen", or, where no frame has
    matched anything yet (best_place null), "no place matched" ("best guess None" before)."""
    place = d.get("best_place")
    if place is not None:
        return f"best guess {place}"
    return "no place matched yet" if d.get("status") == "not_yet" else "no place matched"


def resumed(job: dict[str, Any]) -> str:
    """How often a job was interrupted (robotd stopped or crashed, or the worker was away)
    and resumed from its spooled frames, e.g. "resumed 2x", and how often its sweep started
    again for a lost base link or an odometry that did not carry on; "" for a job never
    cut short.
    Only a job running or succeeded was resumed after each: one failed or cancelled may
    have ended at its last (jobs.on_interrupted = fail, a cancel while it waited). One
    interrupted now was resumed after each but this one, which its state says."""
    n = int(job.get("interruptions") or 0)
    ended = job["state"] in ("failed", "cancelled")
    if job["state"] == "interrupted":
        n -= 1  # "interrupted (interrupted)" said it twice
    marks = []
    if n > 0:
        marks.append(f"{'interrupted' if ended else 'resumed'}{f' {n}x' if n > 1 else ''}")
    # a sweep started again from its first frame after its base link went (base_link)
    k = int((job.get("progress") or {}).get("link_restarts") or 0)
    if k:
        marks.append(f"restarted{f' {k}x' if k > 1 else ''}: base link lost")
    # ... or after a resume whose robot's odometry did not carry on its spooled frames
    j = int((job.get("progress") or {}).get("odometry_restarts") or 0)
    if j:
        marks.append(
            f"restarted{f' {j}x' if j > 1 else ''}: the odometry did not continue (power cycle?)"
        )
    return ", ".join(marks)


def waiting_head(job_id: int) -> str:
    return f"job {job_id} waiting for the offload worker"


def waiting_lines(
    job_id: int,
    attempt: object,
    max_attempts: object,
    retry_s: object,
    reason: object,
    links: list[dict[str, Any]],
) -> list[str]:
    """A job waiting for its worker between tries, as `status` and a follower of the job
    say it: the job's attempt that failed (jobs.max_attempts; each of its link tries, the
    worker line's, had failed), when robotd tries again (in `retry_s` seconds, and at what
    local time: the waits grow, jobs.retry_backoff), why, and each endpoint's why."""
    at = ""
    if isinstance(retry_s, (int, float)):
        at = f", at {time.strftime('%H:%M:%S', time.localtime(time.time() + retry_s))}"
    return [
        f"{waiting_head(job_id)} (attempt {attempt} of {max_attempts} failed; robotd tries again"
        f" in {retry_s} s{at}, the frames so far are kept): {reason}",
        *(f"  {link.get('endpoint')}: {link.get('error')}" for link in links),
    ]


# a job's error in `robotctl jobs`: a worker away's is a paragraph, which a table column
# wraps into dozens of rows; `robotctl job ID` has it whole
SHORT_ERROR_CHARS = 80


def short_error(error: str) -> str:
    """`error`'s first sentence (or line), cut at a word to SHORT_ERROR_CHARS with "…"."""
    first = error.split("\n", 1)[0]
    # a sentence ends before a capital (not at "e.g. the"), a clause at "; "
    end = re.search(r"[.?!](?= [A-Z])|;(?= )", first)
    first = first[: end.end()].rstrip(";") if end else first
    if len(first) <= SHORT_ERROR_CHARS:
        return first
    # the room for "…"; a word cut in two is dropped, one whole to the cut kept
    cut = first[: SHORT_ERROR_CHARS - 1]
    if first[len(cut)] != " " and " " in cut:
        cut = cut.rsplit(" ", 1)[0]
    return cut.rstrip(" ,:;") + "…"


def fmt_ratio(r: float | None) -> str:
    """A next-best/best ratio as robotctl shows it ("-" before there is one)."""
    return "-" if r is None else f"{r:.2f}"


def fmt_score(score: float) -> str:
    """A place's score as robotctl's score table shows it: a whole number without decimals
    ("617", where "617.000" claimed a precision it has not), others to 3 places."""
    return f"{score:.0f}" if float(score).is_integer() else f"{score:.3f}"


def clock(t: object, since: object = None) -> str:
    """Time `t` (seconds since the epoch) in local time, compact: `12-25 14:03`, or just
    `14:05` where it falls on the day of `since`; "" for none (a job not ended yet)."""
    if not isinstance(t, int | float):
        return ""
    at = time.localtime(t)
    if isinstance(since, int | float) and time.localtime(since)[:3] == at[:3]:
        return time.strftime("%H:%M", at)
    return time.strftime("%m-%d %H:%M", at)


def took(seconds: float) -> str:
    """A duration as a person says it: `12 s`, `1 min 52 s`, `3 h 5 min`."""
    s = max(0, round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60} s"
    return f"{s // 3600} h {s % 3600 // 60} min"


def job_times(j: dict[str, Any], now_s: float) -> list[tuple[str, str]]:
    """When job `j` was created and ran, and how long, as `robotctl job ID` says it."""
    created, started, ended = j.get("created_s"), j.get("started_s"), j.get("finished_s")
    out = [("created", clock(created))] if created is not None else []
    if started is not None and ended is not None:
        ran = f"{clock(started)} to {clock(ended, since=started)} ({took(ended - started)})"
        out.append(("ran", ran))
    elif started is not None:
        out.append(("started", f"{clock(started)}, {took(now_s - started)} ago (not ended)"))
    elif ended is not None:
        out.append(("ended", f"{clock(ended)} (never started)"))
    return out


def fewer_lines(got: int, asked: int, reply: dict[str, Any]) -> str:
    """Why `robotctl logs` printed fewer lines than --limit asked: robotd keeps no more."""
    kept = reply.get("kept_events")
    why = (
        f"robotd keeps only its last {kept} events of every kind (frames, decisions and log"
        " lines together), so older lines were dropped"
        if reply.get("dropped")
        else "robotd has logged no more since it started"
    )
    return (
        f"robotctl: {counted(got, 'line')} of the {asked} asked: {why}; the older lines are"
        " in the journal (journalctl -u robotd)"
    )
