"""`robotctl`: drive robotd from a shell. Every command takes --json.

    robotctl status
    robotctl sweep [--learn PLACE [--visit V]] [--full] [--stop-on place|area]
                                                            live progress, then scores + decision
    robotctl rotate DEG
    robotctl stop                                           immediate, bypasses the queue
    robotctl jobs [--limit N] [--state S[,S]] [--kind K[,K]] [--since WHEN]
    robotctl job ID                                         one job, its error whole
    robotctl cancel ID
    robotctl wait ID [--timeout S]                          follow a job to its end, through
                                                            robotd restarts
    robotctl logs [--follow] [--limit N]
    robotctl worker [--timeout S]                           can robotd reach each worker?

The exit codes are robotd.exit_codes' table (every --help ends with it). While the offload
worker is unreachable robotd keeps the job and retries it: robotctl says so and goes on
following it. The parser is robotd.ctl_args.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from robotd.control_client import ControlClient
from robotd.ctl_args import WORKER_MAX_TIMEOUT_S, build_parser, parse
from robotd.exit_codes import (
    CLOSED_STDOUT,
    CTRL_C,
    FAILED,
    OK,
    UNREACHABLE,
    USAGE,
    goes_on,
)
from robotd.status_view import (
    clock,
    fewer_lines,
    job_times,
    outcome,
    resumed,
    short_error,
    status_lines,
)
from robotd.words import counted

__all__ = ["WORKER_MAX_TIMEOUT_S", "build_parser", "main"]


def main(argv: list[str] | None = None) -> int:
    if sys.stdout is None:
        # started with stdout closed (`robotctl sweep >&-`): no answer could be said, and a
        # socket opened now would take stdout's descriptor; so nothing is asked of robotd
        _stderr(
            "stdout is closed (>&-), where robotctl says its answer: nothing was asked of"
            " robotd; to discard the answer, send it to /dev/null (> /dev/null)"
        )
        return USAGE
    args = parse(argv)
    try:
        rc = int(_COMMANDS[args.command](args))
        sys.stdout.flush()  # a closed stdout shows here, not at exit
        return rc
    except BrokenPipeError:
        # Our stdout's reader went away: ControlClient raises a plain ConnectionError for
        # the socket, so a BrokenPipeError here is stdout's (robotd.ctl_console makes rich's
        # one too). Quietly, and without Python's own complaint when it flushes stdout at
        # exit; a job robotctl followed has said it goes on (_submit, robotd.wait).
        with contextlib.suppress(OSError, ValueError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        return CLOSED_STDOUT
    except ConnectionError as err:
        _err(args, "unreachable", str(err))
        return UNREACHABLE
    except TimeoutError as err:
        # A robotd that took the connection but does not answer (stopped, hung, or another
        # program on its socket) is as good as unreachable: 3, which a watchdog checks for;
        # 5 is for a job that goes on past --timeout.
        _err(args, "not_answering", f"robotd did not answer in time: {err}")
        return UNREACHABLE
    except KeyboardInterrupt:
        if args.command in ("sweep", "rotate"):
            # between the request and robotd's answer: the job may be queued all the same
            _err(
                args,
                "interrupted",
                "interrupted before robotd answered: the job may have been queued all the same"
                " (robotctl jobs shows it, robotctl cancel ID stops it)",
            )
        elif args.command == "wait":
            _err(args, "interrupted", goes_on(args.id))
        return CTRL_C


def _stderr(msg: str) -> None:
    """`msg` on stderr, where there is one (print's file=None would be stdout)."""
    if sys.stderr is not None:
        print(f"robotctl: {msg}", file=sys.stderr, flush=True)


def _err(args: argparse.Namespace, code: str, msg: str) -> None:
    if args.json:
        print(json.dumps({"ok": False, "code": code, "error": msg}))
    else:
        print(f"robotctl: {msg}", file=sys.stderr)


def _request(
    args: argparse.Namespace, req: dict[str, Any], timeout_s: float = 5.0
) -> dict[str, Any]:
    with ControlClient(Path(args.socket), timeout_s=timeout_s) as c:
        return c.request(req)


def _simple(
    args: argparse.Namespace,
    req: dict[str, Any],
    show: Any,
    timeout_s: float = 5.0,
    done: Any = lambda reply: True,
) -> int:
    """Send `req`, print its reply (`show`, or JSON); OK where robotd did it and `done`
    (the reply) says it went well, else FAILED."""
    reply = _request(args, req, timeout_s)
    if args.json:
        print(json.dumps(reply))
    elif reply.get("ok"):
        show(reply)
    else:
        print(f"robotctl: {reply.get('error')}", file=sys.stderr)
    return OK if reply.get("ok") and done(reply) else FAILED


# --- commands -----------------------------------------------------------------------------
def cmd_status(args: argparse.Namespace) -> int:
    return _simple(args, {"cmd": "status"}, lambda r: print("\n".join(status_lines(r))))


def cmd_stop(args: argparse.Namespace) -> int:
    def show(r: dict[str, Any]) -> None:
        job = f", job {r['job_id']} stopped" if r.get("job_id") else ""
        print(f"stopped{job}; cancelled waiting jobs: {r['cancelled'] or 'none'}")

    return _simple(args, {"cmd": "stop"}, show)


def cmd_jobs(args: argparse.Namespace) -> int:
    # only the filters given: a request without them lists every job, as before
    asked = {
        k: v
        for k, v in (("states", args.state), ("kinds", args.kind), ("since_s", args.since))
        if v is not None
    }

    def show(r: dict[str, Any]) -> None:
        from rich.table import Table

        from robotd.ctl_console import OutputConsole

        # local times, created-ended: after days of jobs, what tells one row from the next
        t = Table("id", "kind", "state", "when", "what", "frames", "result")
        cut = False
        for j in r["jobs"]:
            out = j.get("error") or outcome(j["kind"], j.get("result") or {})
            cut = cut or short_error(out) != out
            ended = clock(j.get("finished_s"), since=j.get("created_s"))
            when = clock(j.get("created_s")) + (f"-{ended}" if ended else "")
            t.add_row(
                str(j["id"]), j["kind"], _state(j), when, _what(j), _frames(j), short_error(out)
            )
        if not r["jobs"] and asked:
            print(f"no job matches: {_filters(args)}")
            return
        # piped: one line a job, however wide (robotd.ctl_console)
        OutputConsole(unbounded_when_piped=True).print(t)
        if cut:
            print("(errors cut short: robotctl job ID says a job's whole error)")

    return _simple(args, {"cmd": "jobs", "limit": args.limit, **asked}, show)


def _filters(args: argparse.Namespace) -> str:
    """What `robotctl jobs` was asked to list: `state failed or interrupted, kind
    localise, queued since 2026-12-25 14:00:00` (local time)."""
    said = []
    if args.state:
        said.append(f"state {' or '.join(args.state)}")
    if args.kind:
        said.append(f"kind {' or '.join(args.kind)}")
    if args.since is not None:
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(args.since))
        said.append(f"queued since {since}")
    return ", ".join(said)


def cmd_job(args: argparse.Namespace) -> int:
    def show(r: dict[str, Any]) -> None:
        j = r["job"]
        told = (
            *job_times(j, time.time()),
            ("what", _what(j)),
            ("frames", _frames(j)),
            ("worker link", _link_cost(j)),
            ("result", outcome(j["kind"], j.get("result") or {})),
            ("error", j.get("error")),  # whole, where `jobs` cuts it short
        )
        print(f"job {j['id']} {j['kind']}: {_state(j)}")
        for label, value in told:
            if value:
                print(f"{label}: {value}")

    return _simple(args, {"cmd": "job", "id": args.id}, show)


def _state(j: dict[str, Any]) -> str:
    """A job's state with how often it was cut short: `succeeded (resumed)`."""
    return f"{j['state']}{f' ({again})' if (again := resumed(j)) else ''}"


def _what(j: dict[str, Any]) -> str:
    """What a job was asked: a learn's place/visit, a rotate's turn, a localise's `full`
    or `stop on area`."""
    p = j["params"]
    if p.get("place"):
        return f"{p['place']}/{p.get('visit')}"
    if "angle_deg" in p:
        return f"{p['angle_deg']:+.0f} deg"
    asked = ["full" if p.get("full") else "", f"stop on {p['stop_on']}" if p.get("stop_on") else ""]
    return ", ".join(a for a in asked if a)


def _frames(j: dict[str, Any]) -> str:
    """The frames a sweep's result was made from, else those sent so far."""
    return str((j.get("result") or {}).get("frames", j["progress"].get("frames_sent", "")))


def _link_cost(j: dict[str, Any]) -> str:
    """What the worker link cost a sweep (robotd.sweep_frames records it): `2 reconnects,
    13 frames sent again`; empty where it cost nothing (a job that looks clean was)."""
    p = j.get("progress") or {}
    said = []
    if p.get("reconnects"):
        said.append(counted(int(p["reconnects"]), "reconnect"))
    if p.get("frames_replayed"):
        said.append(f"{counted(int(p['frames_replayed']), 'frame')} sent again")
    return ", ".join(said)


def cmd_cancel(args: argparse.Namespace) -> int:
    def show(r: dict[str, Any]) -> None:
        j = r["job"]
        said = f"job {j['id']}: {j['state']}{' (stopping)' if j['cancel_requested'] else ''}"
        if r.get("held"):  # held for a full disk (robotd.held): the robot is still
            said += "; it was held for a full disk and does not resume"
            if not r.get("recorded"):
                said += (
                    " (robotd keeps the cancel in memory and writes it to the job store once"
                    " the disk has room: a restart of robotd before then resumes the job)"
                )
        print(said)

    return _simple(args, {"cmd": "cancel", "id": args.id}, show)


def cmd_logs(args: argparse.Namespace) -> int:
    def line(e: dict[str, Any]) -> str:
        if args.json:
            return json.dumps(e)
        extra = " ".join(
            f"{k}={v}"
            for k, v in e.items()
            if k not in ("event", "message", "time_s", "timestamp", "level")
        )
        ts = time.strftime("%H:%M:%S", time.localtime(e.get("time_s", 0)))
        return f"{ts} {e.get('level', ''):7} {e.get('message', '')} {extra}"

    with ControlClient(Path(args.socket)) as c:
        reply = c.request({"cmd": "logs", "limit": args.limit})
        if not reply.get("ok"):
            _err(args, "failed", str(reply.get("error")))
            return FAILED
        for e in reply["lines"]:
            print(line(e), flush=True)
        if len(reply["lines"]) < args.limit:
            print(fewer_lines(len(reply["lines"]), args.limit, reply), file=sys.stderr)
        if args.follow:
            for e in c.events(timeout_s=1.0):
                if e is not None and e.get("event") == "log":
                    print(line(e), flush=True)
    return OK


def cmd_worker(args: argparse.Namespace) -> int:
    def show(r: dict[str, Any]) -> None:
        for e in r["endpoints"]:
            print(_worker_line(e))

    req = {"cmd": "worker", "timeout_s": args.timeout}
    # robotd answers once every endpoint answered or timed out: about args.timeout
    return _simple(args, req, show, args.timeout + 5.0, lambda r: bool(r.get("all_ok")))


def _worker_line(e: dict[str, Any]) -> str:
    if not e["ok"]:
        return f"{e['endpoint']}: FAILED ({e['kind']}): {e['error']}"
    places = e["places"]
    return (
        f"{e['endpoint']}: ok, {_who(e)}{counted(len(places), 'place')}"
        f"{' (' + ', '.join(places) + ')' if places else ''}, images up to "
        f"{e['max_image_bytes'] / 1e6:.1f} MB, answered in {e['answered_ms']:.0f} ms"
    )


def _who(e: dict[str, Any]) -> str:
    """Who answered, before its places: the worker, or the pool broker and its workers, the
    one that answered (whose places and limit follow) being one of them."""
    pool = e.get("pool")  # absent from a robotd of before pools were told apart
    if pool is None:
        return f"worker {e['worker']}, "
    up, names = pool["workers_up"], pool["workers"]
    more = up - len(names)  # a pool of many: the broker names the first few
    named = ", ".join(names) + (f" and {more} more" if more > 0 else "")
    return (
        f"pool broker, {counted(up, 'worker')} up{f' ({named})' if names else ''}; "
        f"worker {e['worker']} answered: "
    )


def cmd_rotate(args: argparse.Namespace) -> int:
    return _submit(args, {"cmd": "rotate", "angle_deg": args.deg})


def cmd_sweep(args: argparse.Namespace) -> int:
    for flag, given in (("--learn", args.learn), ("--visit", args.visit)):
        if given is not None and not given:
            return _usage(args, f"{flag} needs a name, got an empty one")
    if args.visit is not None and args.learn is None:
        return _usage(args, "--visit needs --learn PLACE")
    req: dict[str, Any] = {"cmd": "sweep", "full": args.full, "frames": args.frames}
    if args.learn is not None:
        for flag, given in (("--stop-on", args.stop_on), ("--coarse", args.coarse)):
            if given is not None:
                return _usage(
                    args,
                    f"{flag} is for localising (a learn turns a step at a time, all the way)",
                )
        req.update(place=args.learn, visit=args.visit)
    else:
        if args.stop_on:
            req["stop_on"] = args.stop_on
        if args.coarse is not None:
            req["coarse_deg"] = args.coarse
    return _submit(args, req)


def _usage(args: argparse.Namespace, msg: str) -> int:
    """A usage error robotctl finds after argparse: said as argparse's are (on stderr,
    and with --json also as a JSON object, code "usage"); USAGE."""
    if args.json:
        print(json.dumps({"ok": False, "code": "usage", "error": msg}))
    _stderr(msg)
    return USAGE


def _submit(args: argparse.Namespace, req: dict[str, Any]) -> int:
    """Queue a job; unless --no-wait, follow its events to the end."""
    if args.no_wait:
        return _simple(args, req, lambda r: print(f"queued job {r['job']['id']}"))
    # Subscribe before queueing, so no event of the job is missed.
    with ControlClient(Path(args.socket)) as events:
        events.subscribe()
        stream = events.events(timeout_s=0.5)
        reply = _request(args, req)
        if not reply.get("ok"):
            _err(args, reply.get("code", "failed"), str(reply.get("error")))
            return FAILED
        job = reply["job"]
        from robotd.progress import follow

        try:
            return follow(args, job, stream, time.monotonic() + args.timeout)
        except BrokenPipeError:
            # stdout's reader went away (`robotctl sweep | head -1`): robotctl stops
            # following and exits 141 (main), robotd goes on with the job; said where it
            # can still be read, as the robot keeps turning
            _stderr(f"output closed: {goes_on(job['id'])}")
            raise
        except ConnectionError as err:
            # robotd gone mid-job (killed, crashed): say what becomes of the job
            _err(
                args,
                "unreachable",
                f"{err} during job {job['id']}: at robotd's next start the job resumes (or"
                f" fails, with jobs.on_interrupted = fail): robotctl wait {job['id']} follows"
                " it",
            )
            return UNREACHABLE
        except KeyboardInterrupt:
            # Ctrl-C ends robotctl, not the job: a user may think the robot stops, so say.
            _err(args, "interrupted", goes_on(job["id"]))
            return CTRL_C


def cmd_wait(args: argparse.Namespace) -> int:
    # imported here: `wait` draws with rich, which would double every other command's start
    # (robotctl stop's on a slow robot PC most of all)
    from robotd.wait import cmd_wait as wait

    return wait(args)


_COMMANDS = {
    "status": cmd_status,
    "sweep": cmd_sweep,
    "rotate": cmd_rotate,
    "stop": cmd_stop,
    "jobs": cmd_jobs,
    "job": cmd_job,
    "cancel": cmd_cancel,
    "logs": cmd_logs,
    "worker": cmd_worker,
    "wait": cmd_wait,
}

if __name__ == "__main__":
    sys.exit(main())
