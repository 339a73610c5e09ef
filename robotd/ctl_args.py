"""robotctl's command line: its parser, its argument types, and its usage errors, which
with --json are also a JSON error object (`code` "usage") on stdout, so a script that reads
robotctl's JSON gets an answer on every exit 2. Each command's --help ends with the exit
codes (robotd.exit_codes). Also the --version that robotd, robotctl and offload share.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
from collections.abc import Callable, Sequence
from datetime import datetime
from typing import NoReturn

from robotd.exit_codes import epilog

DEFAULT_SOCKET = "/run/robotd/control.sock"
DISTRIBUTION = "robot-placerec"  # pyproject's [project] name: the release installed
WORKER_MAX_TIMEOUT_S = 60.0  # robotd.workercheck.MAX_TIMEOUT_S: importing it takes 0.5 s (ZeroMQ)
# robotd.jobs' STATES and KINDS (a test holds them equal): importing it opens vision's modules
JOB_STATES = ("queued", "running", "interrupted", "succeeded", "failed", "cancelled")
JOB_KINDS = ("learn", "localise", "rotate")
_UNIT_S = {"d": 86400.0, "h": 3600.0, "m": 60.0, "s": 1.0}
_DURATION = re.compile(r"(?:\d+(?:\.\d+)?[dhms])+")
_SINCE_FORMS = "a duration (2h, 30m, 1h30m, 45s, 1d), an ISO time (2026-12-25T14:00) or HH:MM today"


class _Parser(argparse.ArgumentParser):
    """argparse's parser, whose usage error is also a JSON object on stdout where the
    command line asked for --json (`json_usage`, set by build_parser)."""

    json_usage = False

    def error(self, message: str) -> NoReturn:
        if self.json_usage:
            print(json.dumps({"ok": False, "code": "usage", "error": f"{self.prog}: {message}"}))
        super().error(message)  # the plain text on stderr, and exit 2, as always


def version_said(prog: str) -> str:
    """`prog --version`'s line: the release installed (its package's version), the wire
    protocol robotd and the workers speak (a peer of another is answered `bad_version`),
    the keypoint database schema offload writes (an offload of an older one cannot open a
    file this one wrote to) and robotd's job store schema: what a lab compares across its
    robots and laptops before and after an upgrade (docs/offload.md section 6)."""
    from importlib.metadata import PackageNotFoundError, version

    from offload.protocol import PROTOCOL_VERSION
    from robotd.jobs_file import SCHEMA_VERSION as JOBS_SCHEMA_VERSION
    from vision.schema import SCHEMA_VERSION

    try:
        release = version(DISTRIBUTION)
    except PackageNotFoundError:
        release = f"unknown ({DISTRIBUTION} not installed: run from a source tree)"
    return (
        f"{prog} {release}: wire protocol {PROTOCOL_VERSION}, keypoint database schema"
        f" {SCHEMA_VERSION}, job store schema {JOBS_SCHEMA_VERSION}"
    )


class VersionAction(argparse.Action):
    """`--version`: print `version_said` and exit 0, importing what it reads only then (a
    command that is not asked for it starts as fast as before)."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS) -> None:
        super().__init__(
            option_strings,
            dest,
            nargs=0,
            default=argparse.SUPPRESS,
            help="print the release, wire protocol and schema versions, and exit",
        )

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: str | Sequence[object] | None,
        option_string: str | None = None,
    ) -> NoReturn:
        print(version_said(parser.prog))
        parser.exit()


def wants_json(argv: Sequence[str]) -> bool:
    """Whether `argv` asks for --json (or an abbreviation argparse takes for it), read
    before argparse has parsed it: a usage error comes before any Namespace."""
    for arg in argv:
        if arg == "--":
            return False
        if len(arg) > 2 and "--json".startswith(arg):
            return True
    return False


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


def _names(what: str, allowed: tuple[str, ...]) -> Callable[[str], list[str]]:
    """An argparse type: one or more of `allowed`, comma-separated (`failed,interrupted`);
    a name not among them is a usage error naming it and what is allowed."""

    def parse(text: str) -> list[str]:
        names = [n.strip() for n in text.split(",")]
        for name in names:
            if name not in allowed:
                got = f"{name!r}" if name else f"an empty {what} in {text!r}"
                raise argparse.ArgumentTypeError(
                    f"unknown {what} {got}: expected one or more of {', '.join(allowed)},"
                    " comma-separated"
                )
        return list(dict.fromkeys(names))

    return parse


def since_s(text: str, now_s: float | None = None) -> float:
    """`--since WHEN` as seconds since the epoch: a duration back from `now_s` (default
    now: `2h`, `30m`, `1h30m`, `45s`, `1d`), an ISO time (`2026-12-25T14:00`, local time
    where it names no zone) or `HH:MM` (or HH:MM:SS) today, local time. Raises
    argparse.ArgumentTypeError naming `text` and the forms taken, also for a time of day
    later than now (one of yesterday's needs its date)."""
    now = time.time() if now_s is None else now_s
    word = text.strip()
    if _DURATION.fullmatch(word):
        parts = re.findall(r"(\d+(?:\.\d+)?)([dhms])", word)
        return now - sum(float(n) * _UNIT_S[unit] for n, unit in parts)
    today = re.fullmatch(r"(\d{1,2}):(\d{2})(?::(\d{2}))?", word)
    try:
        if today:
            hour, minute, second = (int(g or 0) for g in today.groups())
            when = datetime.fromtimestamp(now).replace(
                hour=hour, minute=minute, second=second, microsecond=0
            )
        else:
            when = datetime.fromisoformat(word)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a time: expected {_SINCE_FORMS}"
        ) from None
    at_s = when.timestamp()  # a naive time is local
    if today and at_s > now:
        raise argparse.ArgumentTypeError(
            f"{text!r} today is later than now: give yesterday's with its date"
            f" ({datetime.fromtimestamp(at_s - 86400):%Y-%m-%dT%H:%M})"
        )
    return at_s


def build_parser(json_usage: bool = False) -> argparse.ArgumentParser:
    """robotctl's parser; with `json_usage`, a usage error is also printed as JSON."""
    top = argparse.ArgumentParser(add_help=False)
    top.add_argument("--json", action="store_true", help="machine-readable output")
    top.add_argument(
        "--socket",
        default=os.environ.get("ROBOTD_CONTROL_SOCKET", DEFAULT_SOCKET),
        help=f"robotd's control socket (default $ROBOTD_CONTROL_SOCKET or {DEFAULT_SOCKET})",
    )
    # The same options after the command; SUPPRESS, so `robotctl --json status` keeps them.
    common = _Parser(add_help=False)
    common.add_argument(
        "--json", action="store_true", default=argparse.SUPPRESS, help="machine-readable output"
    )
    common.add_argument("--socket", default=argparse.SUPPRESS, help="robotd's control socket")
    p = _Parser(
        prog="robotctl",
        description="Drive robotd.",
        parents=[top],
        epilog=epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action=VersionAction)
    sub: argparse._SubParsersAction[_Parser] = p.add_subparsers(
        dest="command", required=True, metavar="COMMAND"
    )

    def command(name: str, help: str, description: str | None = None) -> _Parser:
        """A subcommand's parser (a _Parser, as its parent's), its --help ending with the
        exit codes."""
        return sub.add_parser(
            name,
            parents=[common],
            help=help,
            description=description,
            epilog=epilog(),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )

    command("status", "daemon, base and current job")
    sw = command("sweep", "turn and localise (or learn a place)")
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
    sw.add_argument("--no-wait", action="store_true", help="queue the job, print its id and return")
    sw.add_argument(
        "--timeout", type=_seconds(), default=900.0, metavar="S", help="seconds to wait (900)"
    )
    rot = command("rotate", "turn on the spot by DEG (CCW +)")
    rot.add_argument(
        "deg",
        type=float,
        help="degrees to turn, counter-clockwise positive, -360 to 360 (robotd refuses more)",
    )
    rot.add_argument(
        "--no-wait", action="store_true", help="queue the turn, print its job id and return"
    )
    rot.add_argument(
        "--timeout", type=_seconds(), default=120.0, metavar="S", help="seconds to wait (120)"
    )
    command("stop", "stop the robot now, cancel waiting jobs")
    jobs = command("jobs", "the queue and its history")
    jobs.add_argument(
        "--limit", type=_count, default=20, metavar="N", help="the newest N jobs (20)"
    )
    jobs.add_argument(
        "--state",
        type=_names("state", JOB_STATES),
        metavar="STATE[,STATE]",
        help=f"only jobs in these states: {', '.join(JOB_STATES)}",
    )
    jobs.add_argument(
        "--kind",
        type=_names("kind", JOB_KINDS),
        metavar="KIND[,KIND]",
        help=f"only jobs of these kinds: {', '.join(JOB_KINDS)}",
    )
    jobs.add_argument(
        "--since",
        type=since_s,
        metavar="WHEN",
        help=f"only jobs queued since WHEN: {_SINCE_FORMS}",
    )
    one = command("job", "one job: its state, result and whole error")
    one.add_argument("id", type=int, help="the job's id (robotctl jobs lists them)")
    can = command("cancel", "cancel a job")
    can.add_argument(
        "id",
        type=int,
        help="the job's id (robotctl jobs lists them); a running job stops at once",
    )
    wt = command(
        "wait",
        "follow a job to its end (one queued with --no-wait, or resumed after a restart)",
        description="Follow job ID from where it is to its end, with the live progress and "
        "answer `robotctl sweep` shows, and exit with its code; a job that has ended is "
        "shown at once. Where robotd is not listening (yet, or any more: restarted, "
        "killed), wait for it to come up, within --timeout, and follow the resumed job.",
    )
    wt.add_argument("id", type=int, help="the job's id (robotctl jobs lists them)")
    wt.add_argument(
        "--timeout", type=_seconds(), default=900.0, metavar="S", help="seconds to wait (900)"
    )
    lg = command("logs", "robotd's recent log lines")
    lg.add_argument(
        "--limit", type=_count, default=50, metavar="N", help="the newest N log lines (50)"
    )
    lg.add_argument("-f", "--follow", action="store_true", help="keep printing new lines")
    wk = command(
        "worker",
        "ping each worker endpoint: who answered, or why not",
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
    for parser in (p, *sub.choices.values()):
        parser.json_usage = json_usage
    return p


def parse(argv: Sequence[str] | None) -> argparse.Namespace:
    """robotctl's arguments from `argv` (default: the process's). Raises SystemExit(2)
    on a usage error, after saying it (and, with --json, as JSON too)."""
    given = list(sys.argv[1:] if argv is None else argv)
    return build_parser(wants_json(given)).parse_args(given)
