"""`robotctl`: drive robotd from a shell. Every command takes --json.

    robotctl status
    robotctl sweep [--learn PLACE [--visit V]] [--full] [--stop-on place|area]
                                                            live progress, then scores + decision
    robotctl rotate DEG
    robotctl stop                                           immediate, bypasses the queue
    robotctl jobs [--limit N]
    robotctl job ID                                         one job, its error whole
    robotctl cancel ID
    robotctl wait ID [--timeout S]                          follow a job to its end, through
                                                            robotd restarts
    robotctl logs [--follow] [--limit N]
    robotctl worker [--timeout S]                           can robotd reach each worker?

Exit codes: 0 done; 1 the job failed or robotd refused the request; 2 usage (a --timeout,
--frames or --limit of 0 too); 3 robotd is not reachable or does not answer; 4 the job was
cancelled or stopped; 5 timed out waiting for the job (--timeout), which goes on; 6 a
localise sweep ended without a safe decision (the place is not known for sure; with
--stop-on area, nor its area); 7 robotd stopped (shut down) during the job, which resumes
when robotd starts again;
141 the reader of robotctl's output went away (`robotctl jobs | head`), as a process killed
by SIGPIPE; 130 Ctrl-C (a job it followed goes on in robotd: robotctl says so and how to
cancel it). `robotctl worker` exits 0 when every endpoint of worker.endpoints answered, 1
when one did not (its line says why), 3 when robotd is unreachable. While the offload
worker is unreachable robotd keeps the job and retries it: robotctl says so and goes on
following it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import stat
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from robotd.control_client import ControlClient
from robotd.status_view import outcome, resumed, short_error, status_lines
from robotd.words import counted

OK, FAILED, USAGE, UNREACHABLE, CANCELLED, TIMEOUT, NOT_SURE = 0, 1, 2, 3, 4, 5, 6
INTERRUPTED = 7
CLOSED_STDOUT = 128 + 13  # 141: a shell's code for a process killed by SIGPIPE
CTRL_C = 128 + 2  # 130: a shell's code for a process ended by Ctrl-C (SIGINT)
DEFAULT_SOCKET = "/run/robotd/control.sock"
WORKER_MAX_TIMEOUT_S = 60.0  # robotd.workercheck.MAX_TIMEOUT_S: importing it takes 0.5 s (ZeroMQ)


def _seconds(most_s: float = math.inf) -> Callable[[str], float]:
    """An argparse type: a finite number of seconds above 0 and at most `most_s`, so a
    timeout of 0 is a usage error naming its option, not a job queued and left at once."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
        if not (math.isfinite(value) and 0 < value <= most_s):
            most = "" if math.isinf(most_s) else f" and at most {most_s:g}"
            raise argparse.ArgumentTypeError(
                f"must be a number of seconds above 0{most}, got {text}"
            )
        return value

    return parse


def _count(text: str) -> int:
    """An argparse type: a whole number above 0 (robotd reads a --limit of 0 or less as
    none, or all)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number above 0, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    top = argparse.ArgumentParser(add_help=False)
    top.add_argument("--json", action="store_true", help="machine-readable output")
    top.add_argument(
        "--socket",
        default=os.environ.get("ROBOTD_CONTROL_SOCKET", DEFAULT_SOCKET),
        help=f"robotd's control socket (default $ROBOTD_CONTROL_SOCKET or {DEFAULT_SOCKET})",
    )
    # The same options after the command; SUPPRESS, so `robotctl --json status` keeps them.
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--json", action="store_true", default=argparse.SUPPRESS, help="machine-readable output"
    )
    common.add_argument("--socket", default=argparse.SUPPRESS, help="robotd's control socket")
    p = argparse.ArgumentParser(prog="robotctl", description="Drive robotd.", parents=[top])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    sub.add_parser("status", parents=[common], help="daemon, base and current job")
    sw = sub.add_parser("sweep", parents=[common], help="turn and localise (or learn a place)")
    sw.add_argument("--learn", metavar="PLACE", help="learn PLACE instead of localising")
    sw.add_argument("--visit", metavar="V", help="visit name for --learn (default: a timestamp)")
    sw.add_argument("--full", action="store_true", help="turn all the way (no early stop)")
    sw.add_argument(
        "--stop-on",
        choices=("place", "area"),
        help="stop early once sure of the place (default) or of its area, where one is "
        "declared (default: robotd's sweep.stop_on)",
    )
    sw.add_argument(
        "--frames", type=_count, metavar="N", help="frames in the sweep (default: the setting)"
    )
    sw.add_argument(
        "--coarse",
        type=float,
        metavar="DEG",
        help="look round every DEG deg first, then in between (a multiple of the step; 0: "
        "one step at a time; default: robotd's sweep.coarse_deg)",
    )
    sw.add_argument("--no-wait", action="store_true", help="queue the job and return")
    sw.add_argument(
        "--timeout", type=_seconds(), default=900.0, metavar="S", help="seconds to wait (900)"
    )
    rot = sub.add_parser("rotate", parents=[common], help="turn on the spot by DEG (CCW +)")
    rot.add_argument("deg", type=float)
    rot.add_argument("--no-wait", action="store_true")
    rot.add_argument(
        "--timeout", type=_seconds(), default=120.0, metavar="S", help="seconds to wait (120)"
    )
    sub.add_parser("stop", parents=[common], help="stop the robot now, cancel waiting jobs")
    jobs = sub.add_parser("jobs", parents=[common], help="the queue and its history")
    jobs.add_argument(
        "--limit", type=_count, default=20, metavar="N", help="the newest N jobs (20)"
    )
    one = sub.add_parser("job", parents=[common], help="one job: its state, result and whole error")
    one.add_argument("id", type=int)
    can = sub.add_parser("cancel", parents=[common], help="cancel a job")
    can.add_argument("id", type=int)
    wt = sub.add_parser(
        "wait",
        parents=[common],
        help="follow a job to its end (one queued with --no-wait, or resumed after a restart)",
        description="Follow job ID from where it is to its end, with the live progress and "
        "answer `robotctl sweep` shows, and exit with its code; a job that has ended is "
        "shown at once. Where robotd goes away meanwhile (restarted, killed), wait for it to "
        "come back and follow the resumed job.",
    )
    wt.add_argument("id", type=int)
    wt.add_argument(
        "--timeout", type=_seconds(), default=900.0, metavar="S", help="seconds to wait (900)"
    )
    lg = sub.add_parser("logs", parents=[common], help="robotd's recent log lines")
    lg.add_argument(
        "--limit", type=_count, default=50, metavar="N", help="the newest N log lines (50)"
    )
    lg.add_argument("-f", "--follow", action="store_true", help="keep printing new lines")
    wk = sub.add_parser(
        "worker",
        parents=[common],
        help="ping each worker endpoint: who answered, or why not",
        description="Ping each of robotd's worker.endpoints with robotd's keys: the worker's "
        "name, places and image limit, or why it did not answer (nothing listening, this "
        "robot's key not authorised, a failed handshake, no answer). Exit 0 when every "
        "endpoint answered, 1 when one did not, 3 when robotd is unreachable.",
    )
    wk.add_argument(
        "--timeout",
        type=_seconds(WORKER_MAX_TIMEOUT_S),
        default=2.0,
        metavar="S",
        help=f"seconds to wait for each endpoint (2, at most {WORKER_MAX_TIMEOUT_S:g})",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        rc = int(_COMMANDS[args.command](args))
        sys.stdout.flush()  # a closed stdout shows here, not at exit
        return rc
    except BrokenPipeError:
        # Our stdout's reader went away: ControlClient raises a plain ConnectionError for
        # the socket, so a BrokenPipeError here is stdout's. Quietly, and without Python's
        # own complaint when it flushes stdout at exit.
        with contextlib.suppress(OSError, ValueError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        return CLOSED_STDOUT
    except ConnectionError as err:
        _err(args, "unreachable", _not_a_socket(Path(args.socket)) or str(err))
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
            _err(args, "interrupted", _goes_on(args.id))
        return CTRL_C


def _not_a_socket(path: Path) -> str | None:
    """Why robotd is not listening on `path`, where it is there but not a socket (connecting
    to a file says only "Connection refused"); None where it is a socket, or absent."""
    try:
        mode = path.stat().st_mode
    except OSError:
        return None
    if stat.S_ISSOCK(mode):
        return None
    what = "a folder, not" if stat.S_ISDIR(mode) else "a file, not" if stat.S_ISREG(mode) else "not"
    return f"robotd is not listening on {path}: it is {what} a socket (is --socket right?)"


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
    def show(r: dict[str, Any]) -> None:
        from rich.console import Console
        from rich.table import Table

        t = Table("id", "kind", "state", "what", "frames", "result")
        cut = False
        for j in r["jobs"]:
            out = j.get("error") or outcome(j["kind"], j.get("result") or {})
            cut = cut or short_error(out) != out
            t.add_row(str(j["id"]), j["kind"], _state(j), _what(j), _frames(j), short_error(out))
        Console().print(t)
        if cut:
            print("(errors cut short: robotctl job ID says a job's whole error)")

    return _simple(args, {"cmd": "jobs", "limit": args.limit}, show)


def cmd_job(args: argparse.Namespace) -> int:
    def show(r: dict[str, Any]) -> None:
        j = r["job"]
        told = (
            ("what", _what(j)),
            ("frames", _frames(j)),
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


def cmd_cancel(args: argparse.Namespace) -> int:
    return _simple(
        args,
        {"cmd": "cancel", "id": args.id},
        lambda r: print(
            f"job {r['job']['id']}: {r['job']['state']}"
            f"{' (stopping)' if r['job']['cancel_requested'] else ''}"
        ),
    )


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
        f"{e['endpoint']}: ok, worker {e['worker']}, {counted(len(places), 'place')}"
        f"{' (' + ', '.join(places) + ')' if places else ''}, images up to "
        f"{e['max_image_bytes'] / 1e6:.1f} MB, answered in {e['answered_ms']:.0f} ms"
    )


def cmd_rotate(args: argparse.Namespace) -> int:
    return _submit(args, {"cmd": "rotate", "angle_deg": args.deg})


def cmd_sweep(args: argparse.Namespace) -> int:
    for flag, given in (("--learn", args.learn), ("--visit", args.visit)):
        if given is not None and not given:
            print(f"robotctl: {flag} needs a name, got an empty one", file=sys.stderr)
            return USAGE
    if args.visit is not None and args.learn is None:
        print("robotctl: --visit needs --learn PLACE", file=sys.stderr)
        return USAGE
    req: dict[str, Any] = {"cmd": "sweep", "full": args.full, "frames": args.frames}
    if args.learn is not None:
        for flag, given in (("--stop-on", args.stop_on), ("--coarse", args.coarse)):
            if given is not None:
                print(
                    f"robotctl: {flag} is for localising (a learn turns a step at a time, all"
                    " the way)",
                    file=sys.stderr,
                )
                return USAGE
        req.update(place=args.learn, visit=args.visit)
    else:
        if args.stop_on:
            req["stop_on"] = args.stop_on
        if args.coarse is not None:
            req["coarse_deg"] = args.coarse
    return _submit(args, req)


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
            _err(args, "interrupted", _goes_on(job["id"]))
            return CTRL_C


def _goes_on(job_id: int) -> str:
    """What Ctrl-C of robotctl following a job says: the job goes on without it."""
    return (
        f"stopped following job {job_id}; robotd goes on with it (robotctl cancel {job_id}"
        f" stops it, robotctl wait {job_id} follows it again)"
    )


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
