"""`robotctl wait ID`: follow a job robotctl did not start, or no longer follows, to its end.

A lab queues a sweep with `--no-wait`, or its `robotctl sweep` ended when robotd went away
(a crash, `systemctl restart`), and the job resumes at robotd's next start: `wait` shows
the job from where it is (its live progress, or its answer if it has ended already) and
exits with the job's own code, as `robotctl sweep` would have. Where robotd goes away
under it, `wait` waits for robotd to come back, until its timeout, and follows the resumed
job: a restart is not the job's end. Where robotd is not listening when `wait` starts (as
while systemd restarts it, which `robotctl sweep` says to follow with `wait`), `wait` says
so once and waits for it the same way; a socket it may not use (a group to join, a file)
is exit 3 at once.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from robotd.control_client import ControlClient, NotListeningError
from robotd.exit_codes import FAILED, INTERRUPTED, UNREACHABLE, goes_on
from robotd.progress import follow, plain_console, report, waiting_line

RECONNECT_S = 0.5  # how often to knock while robotd is away: systemd restarts it in ~1 s


def cmd_wait(args: argparse.Namespace) -> int:
    """Raises ConnectionError where robotd's socket cannot be used at the start (permission,
    not a socket: exit 3); one nobody listens on yet is waited for."""
    deadline = time.monotonic() + args.timeout
    try:
        ControlClient(Path(args.socket)).close()
    except NotListeningError as err:
        # robotd restarting (or not started yet): wait for it, within --timeout
        _say(
            args,
            err,
            f"{err}; waiting up to {args.timeout:g} s for robotd to come up and follow job"
            f" {args.id}",
        )
        if not _back(Path(args.socket), deadline):
            return _unreachable(
                args, f"robotd did not come up within --timeout ({args.timeout:g} s): {err}"
            )
    away = False
    while True:
        try:
            rc = _follow_once(args, deadline)
        except BrokenPipeError:
            # stdout's reader went away (a ConnectionError too, but not robotd's): exit 141
            # (robotctl.main), and robotd goes on with the job
            if sys.stderr is not None:
                print(f"robotctl: output closed: {goes_on(args.id)}", file=sys.stderr)
            raise
        except ConnectionError as err:
            if not away and time.monotonic() < deadline:
                # robotd went away (killed, restarted): its next start resumes the job
                _say(
                    args,
                    err,
                    f"{err} during job {args.id}; waiting for robotd to come back and resume it",
                )
            rc, away = None, True
        if rc is not None:
            return rc
        if not _back(Path(args.socket), deadline):
            return _unreachable(
                args,
                f"robotd did not come back within the timeout; job {args.id} resumes at its"
                f" next start (robotctl wait {args.id} follows it then)",
            )
        away = False  # back: a later going away is said again


def _unreachable(args: argparse.Namespace, msg: str) -> int:
    """Say why robotd was not reached within --timeout (`msg`): UNREACHABLE."""
    if args.json:
        print(json.dumps({"ok": False, "code": "unreachable", "error": msg}))
    else:
        print(f"robotctl: {msg}", file=sys.stderr)
    return UNREACHABLE


def _follow_once(args: argparse.Namespace, deadline: float) -> int | None:
    """Follow the job on one connection: its exit code, or None where robotd is stopping
    and the job resumes at its next start."""
    with ControlClient(Path(args.socket)) as events:
        # Subscribe before reading the job, so no event after the read is missed.
        events.subscribe()
        stream = events.events(timeout_s=0.5)
        with ControlClient(Path(args.socket)) as c:
            reply = c.request({"cmd": "job", "id": args.id})
            status = c.request({"cmd": "status"}) if reply.get("ok") else {}
        if not reply.get("ok"):
            if args.json:
                print(json.dumps(reply))
            else:
                print(f"robotctl: {reply.get('error')}", file=sys.stderr)
            return FAILED
        job: dict[str, Any] = reply["job"]
        if job["state"] in ("succeeded", "failed", "cancelled"):
            return report(args, job, {})
        waiting, running = status.get("waiting"), status.get("job")
        if job["state"] == "queued" and running and not args.json:
            # nothing comes from a queued job until it runs: say what it waits behind
            print(f"job {args.id} is queued behind job {running['id']} ({running['kind']})")
        if waiting and waiting.get("job_id") == args.id and not waiting.get("checking"):
            # between two tries: nothing comes from the job until the next, so say why now
            # (while robotd checks the link, its job_waiting event with the reasons is yet
            # to come, and the follower says that one)
            ev = {**waiting, "event": "job_waiting", "retry_after_s": waiting["retry_in_s"]}
            if args.json:
                print(json.dumps(ev), flush=True)
            else:
                plain_console().print(waiting_line(args.id, ev))
        rc = follow(args, job, stream, deadline, resumes=True)
        return None if rc == INTERRUPTED else rc


def _back(sock: Path, deadline: float) -> bool:
    """Wait for robotd's socket to answer again; False at `deadline`."""
    while time.monotonic() < deadline:
        try:
            with ControlClient(sock, timeout_s=2.0) as c:
                if c.request({"cmd": "status"}).get("ok"):
                    return True
        except (ConnectionError, TimeoutError):
            pass
        time.sleep(RECONNECT_S)
    return False


def _say(args: argparse.Namespace, err: object, msg: str) -> None:
    """Say, once, that robotd is away (`err`) and wait waits for it (`msg`, in words; with
    --json, a `robotd_away` object)."""
    if args.json:
        print(
            json.dumps({"event": "robotd_away", "job_id": args.id, "error": str(err)}), flush=True
        )
    else:
        print(f"robotctl: {msg} (Ctrl-C stops waiting, not the job)", flush=True)
