"""The control commands robotd answers (robotd.control's requests, robotctl's commands).

Each checks its request, refusing a bad one with a ValueError naming the field before the
robot moves or a job is queued, acts through the Daemon and shapes the reply. `handle` is
the control server's handler (through `Daemon.handle`), so it runs on the server's threads:
it reads the job store, the event bus and the base's snapshot, and changes nothing but
through the daemon's `enqueue`, `stop` and `cancel`, which are safe against its loop.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from robotd.base_connect import RETRY_S
from robotd.errors import HalError, JobError, field_errors
from robotd.jobs import KINDS, STATES
from robotd.settings import STOP_ON, SweepSection
from vision.names import NAME_RULE, check_name

if TYPE_CHECKING:
    from robotd.daemon import Daemon
    from robotd.jobs import Job

# A base snapshot older than this means its link is down (ARCOS: a SIP every 100 ms).
STALE_STATUS_S = 2.0
SWEEP_OVERRIDES = ("frames", "step_deg", "coarse_deg")  # a sweep request's SweepSection keys


def handle(d: Daemon, req: dict[str, Any]) -> dict[str, Any]:
    """Answer one control request. Raises ValueError, JobError."""
    cmd = req["cmd"]
    fn = COMMANDS.get(cmd) if isinstance(cmd, str) else None
    if fn is None:
        # subscribe is the control server's own: it turns the connection into a stream
        raise ValueError(f"unknown command {cmd!r}: expected {', '.join(COMMANDS)}, subscribe")
    return fn(d, req)


def _stop(d: Daemon, req: dict[str, Any]) -> dict[str, Any]:
    t0 = time.monotonic()
    job, cancelled = d.stop()
    return {
        "stopped": True,
        "job_id": job.id if job else None,
        "cancelled": cancelled,
        "latency_ms": round((time.monotonic() - t0) * 1000, 1),
    }


def _status(d: Daemon, req: dict[str, Any]) -> dict[str, Any]:
    current = d.current
    job = None
    if current is not None:
        # fresh from the store: the claim-time copy has the progress it started with
        with contextlib.suppress(JobError):
            job = d.store.get(current.id)
    # between a try that found no worker and the next the loop is not idle: it waits
    waiting = d.waiting
    held = d.disk.status  # a full disk holds the jobs (robotd.held)
    idle = "disk_full" if held else "idle"
    pending = d.stop_pending  # read before the store: the loop may write it meanwhile
    cancelled = set(pending[0]) if pending else set()
    return {
        "state": "running" if current else ("waiting" if waiting else idle),
        "job": job.to_dict() if job else None,
        "waiting": waiting,
        "disk_full": held,
        # the jobs that wait their turn: not the one waiting for its worker (said above),
        # nor those a stop cancelled that the full disk has not taken yet (claimed never)
        "queued": sum(
            j.id != (waiting or {}).get("job_id") and j.id not in cancelled
            for j in d.store.list(limit=1000, states=("queued", "interrupted"))
        ),
        "stop_pending": (
            {"job_ids": pending[0], "reason": pending[1], "recorded": False} if pending else None
        ),
        "uptime_s": round(d.uptime_s, 1),
        "base": _base_status(d),
        "camera": _camera_status(d),
        "worker": {
            "endpoints": d.s.worker.endpoints,
            "insecure": d.s.worker.insecure,
            # a running job's requests the worker has not answered yet, and for how long:
            # a worker gone quiet shows here before the tries run out (job_waiting)
            "unanswered": d.link.waiting() if current is not None else None,
        },
        "last_decision": _last_decision(d, job),
    }


def _last_decision(d: Daemon, running: Job | None) -> dict[str, Any] | None:
    """The decision `status` shows, with the job it came from (`job_id`): the running
    localise's newest, else the final one of the newest localise that succeeded. Not the
    executor's newest frame decision once the job has ended: a sweep's end may decide
    otherwise (a --full turn's `unknown`, where its last frame said `not_yet`)."""
    newest = d.executor.last_decision
    # the executor's is the sweep before's until the running one's first decision comes
    if running is not None and newest and newest.get("sweep_id") == running.sweep_id:
        return {**newest, "job_id": running.id}
    # the newest few: a lab's queue is mostly sweeps, and this runs on every status
    for job in d.store.list(limit=50, states=("succeeded",)):
        decision = (job.result or {}).get("decision") if job.kind == "localise" else None
        if decision:
            return {**decision, "job_id": job.id}
    return None


def _camera_status(d: Daemon) -> dict[str, Any]:
    """The camera's URL; while a sweep waits for it to give a frame again, for how long."""
    since = d.executor.camera_lost_since
    out: dict[str, Any] = {"url": d.s.camera.url}
    if since is not None:
        out.update(no_frame_s=round(d.executor.clock() - since, 1), wait_s=d.s.camera.lost_wait_s)
    return out


def _base_status(d: Daemon) -> dict[str, Any]:
    """The base's newest snapshot and how old it is: a base whose link is down keeps
    its last one (ARCOS sends a SIP every 100 ms), which must not read as healthy. A base
    not connected since start-up (robotd.base_connect) says why, `connected` false."""
    out: dict[str, Any] = {"url": d.s.base.url}
    absent = d.base_not_connected
    if absent is not None:  # absent or silent since start-up: robotd tries again
        wait_s = d.s.base.link_wait_s
        return {
            **out,
            "link": "down",
            "connected": False,
            "error": f"not connected: {absent} (robotd tries again every {RETRY_S:g} s; a job"
            f" waits up to {wait_s:g} s for it, base.link_wait_s)",
        }
    out["connected"] = True
    try:
        st = d.base.status()
    except HalError as err:
        return {**out, "link": "down", "error": str(err)}
    age_s = max(0.0, time.monotonic() - st.stamp_s)
    # down as soon as the backend knows it (a lost link it reconnects), else once stale
    why = d.base.link_down()
    if why is not None:
        out["error"] = why
    return {
        **out,
        "link": "up" if why is None and age_s <= STALE_STATUS_S else "down",
        "status_age_s": round(age_s, 1),
        "heading_deg": round(st.pose.heading_deg, 2),
        "x_mm": round(st.pose.x_mm, 1),
        "y_mm": round(st.pose.y_mm, 1),
        "battery_v": st.battery_v,
        "moving": st.moving,
        "motors_enabled": st.motors_enabled,
        "safety_fault": st.safety_fault,
    }


def _sweep(d: Daemon, req: dict[str, Any]) -> dict[str, Any]:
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
    params.update(_sweep_overrides(req, d.s.sweep, learn=place is not None))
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
    return {"job": d.enqueue(kind, params).to_dict()}


def _sweep_overrides(req: dict[str, Any], sweep: SweepSection, learn: bool) -> dict[str, Any]:
    """The request's frames, step_deg and coarse_deg, checked by the settings' own rule
    (SweepSection) over the `sweep` settings they override. Raises ValueError naming the
    field."""
    given = {k: req[k] for k in SWEEP_OVERRIDES if req.get(k) is not None}
    if not given:
        return {}
    merged: dict[str, Any] = {**sweep.model_dump(), **given}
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


def _name(value: Any, what: str) -> str:
    """`value` where it is a place or visit name the worker takes (vision.names' rule);
    ValueError naming it and the rule otherwise."""
    if not isinstance(value, str):
        raise ValueError(f"{what} must be a string ({NAME_RULE}), got {value!r}")
    return check_name(value, what)


def _default_visit() -> str:
    return time.strftime("%Y%m%dT%H%M%S", time.gmtime())


def _rotate(d: Daemon, req: dict[str, Any]) -> dict[str, Any]:
    angle = float(req["angle_deg"])
    if not -360.0 <= angle <= 360.0:
        raise ValueError(f"angle_deg must be within [-360, 360], got {angle}")
    return {"job": d.enqueue("rotate", {"angle_deg": angle}).to_dict()}


def _jobs(d: Daemon, req: dict[str, Any]) -> dict[str, Any]:
    """The newest `limit` jobs, only those in `states`, of `kinds` and created at or after
    `since_s` (seconds since the epoch) where the request gives them."""
    states = _among(req, "states", STATES)
    kinds = _among(req, "kinds", KINDS)
    since_s = req.get("since_s")
    if since_s is not None and (
        isinstance(since_s, bool)
        or not isinstance(since_s, (int, float))
        or not math.isfinite(since_s)
    ):
        raise ValueError(f"since_s must be a time in seconds since the epoch, got {since_s!r}")
    pending = d.stop_pending  # read before the store: the loop may write it meanwhile
    listed = d.store.list(limit=_limit(req, 20), states=states, kinds=kinds, since_s=since_s)
    return {"jobs": [_as_robotd_holds(j, pending) for j in listed]}


def _among(req: dict[str, Any], key: str, allowed: tuple[str, ...]) -> tuple[str, ...] | None:
    """The request's `key`, a list of names each in `allowed`, or None where it gives none;
    ValueError naming the value and what is allowed otherwise."""
    given = req.get(key)
    if given is None:
        return None
    if not isinstance(given, list) or not given:
        raise ValueError(f"{key} must be a list of {', '.join(allowed)}, got {given!r}")
    wrong = [v for v in given if v not in allowed]
    if wrong:
        raise ValueError(f"{key}: unknown {wrong[0]!r}: expected one of {', '.join(allowed)}")
    return tuple(given)


def _job(d: Daemon, req: dict[str, Any]) -> dict[str, Any]:
    # the store's NoSuchJobError (`no_such_job`) tells a script a job not held from one
    # that ended (its cancel: JobEndedError, `already_ended`)
    pending = d.stop_pending
    return {"job": _as_robotd_holds(d.store.get(int(req["id"])), pending)}


def _as_robotd_holds(job: Job, pending: tuple[list[int], str] | None) -> dict[str, Any]:
    """`job` as robotd holds it: one a stop cancelled whose cancel the full disk has not
    taken yet (Daemon.stop_pending: robotd claims none of them, and writes it before any
    claim) is cancelled, `recorded` false, though the job store still says it waits."""
    out = job.to_dict()
    if pending and job.id in pending[0] and job.state in ("queued", "interrupted"):
        out.update(
            state="cancelled",
            error=f"{pending[1]} (not yet written: the disk is full)",
            recorded=False,
        )
    return out


def _cancel(d: Daemon, req: dict[str, Any]) -> dict[str, Any]:
    pending = d.stop_pending
    if pending and int(req["id"]) in pending[0]:
        # a stop cancelled it already, kept in memory: a cancel of its own would be
        # refused for the full disk, saying it is still queued
        owed = _as_robotd_holds(d.store.get(int(req["id"])), pending)
        if owed["state"] == "cancelled":
            return {"job": owed, "held": False, "recorded": owed.get("recorded", True)}
    job, recorded = d.cancel(int(req["id"]))
    # a job held for a full disk (robotd.held): `recorded` false while its cancel is kept
    # in robotd's memory only, for the job store to take once there is room
    held = recorded is not None
    return {"job": job.to_dict(), "held": held, "recorded": recorded is not False}


def _logs(d: Daemon, req: dict[str, Any]) -> dict[str, Any]:
    kept, dropped = d.bus.kept
    # `kept` and `dropped` tell robotctl why it got fewer lines than asked (robotctl logs)
    lines = d.bus.recent(_limit(req, 100), event="log")
    return {"lines": lines, "kept_events": kept, "dropped": dropped}


def _limit(req: dict[str, Any], default: int) -> int:
    """The request's `limit`, the newest so many: a whole number above 0 (0 read as none
    and -1 as all, one command each way, before); ValueError naming it otherwise."""
    limit = req.get("limit", default)
    if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
        raise ValueError(f"limit must be a whole number above 0, got {limit!r}")
    return limit


def _worker(d: Daemon, req: dict[str, Any]) -> dict[str, Any]:
    """Ping each worker endpoint with a client of its own (robotd.workercheck): on the
    control server's thread, blocking up to the request's `timeout_s`; the loop's
    client is not thread-safe and is left alone."""
    from robotd.workercheck import check_workers

    endpoints = check_workers(d.s, float(req.get("timeout_s", 2.0)))
    return {"all_ok": all(e["ok"] for e in endpoints), "endpoints": endpoints}


# in the order the unknown command's error lists them
COMMANDS: dict[str, Callable[[Daemon, dict[str, Any]], dict[str, Any]]] = {
    "status": _status,
    "sweep": _sweep,
    "rotate": _rotate,
    "stop": _stop,
    "jobs": _jobs,
    "job": _job,
    "cancel": _cancel,
    "logs": _logs,
    "worker": _worker,
}
