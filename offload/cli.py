"""`offload`: the laptop-side command line (database, datasets, benchmark, worker, keys).

Each command group lives in its own module with a `register(subparsers)` function, so the
heavy imports (OpenCV, faiss, ZeroMQ) happen only when that command runs.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import signal
import sqlite3
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

from robotd.ctl_args import VersionAction
from robotd.errors import DatabaseBusyError, RobotdError

# One module a command group; each defines register(subparsers).
_GROUPS = (
    "offload.cli_db",  # offload db import|stats|prune
    "offload.cli_dataset",  # offload dataset render, offload world ...
    "offload.cli_bench",  # offload bench
    "offload.cli_serve",  # offload serve, offload pool, offload keys
)


# A script tells "try again later" (75, EX_TEMPFAIL of sysexits.h) from "the command is
# wrong" (2) and "the system refused" (1); systemd restarts offload-worker.service on 1 and
# 75, not on 2 (RestartPreventExitStatus=2). docs/offload.md lists them too.
EXIT_BUSY = 75
EXIT_CODES = f"""exit codes:
  0    done
  1    the system refused: a full disk, a file or folder that cannot be read or
       written, ZeroMQ (an address in use)
  2    the command is wrong: usage, a missing, foreign or damaged file, a name the
       database does not hold (no place 'nowhere'), a database of a newer offload;
       it fails the same way again until it is changed
  {EXIT_BUSY}   busy: a keypoint database locked by another process (a worker storing a
       learn, another offload db command); nothing was changed: try again later
  130  interrupted (Ctrl-C, or SIGTERM but to offload serve and pool, which stop cleanly)
  141  the reader of its output went away (offload db stats --json | head)"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="offload",
        description=__doc__.splitlines()[0],
        epilog=EXIT_CODES,
        formatter_class=argparse.RawDescriptionHelpFormatter,  # the epilog's lines kept
    )
    parser.add_argument("--version", action=VersionAction)  # the release, protocol, schemas
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in _GROUPS:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one command. Exit 75 (EXIT_BUSY) with its message for a database another
    process holds locked (DatabaseBusyError, SQLite's busy: try again later); exit 2 for
    the project's other errors (RobotdError: a bad input, named); exit 1 with a message
    for what the system refused (OSError, ZeroMQ, SQLite's other operational errors: a
    full disk, a read-only file); any other exception is a bug and keeps its traceback
    (EXIT_CODES, `offload --help`)."""
    from vision.alloc import tune_for_frames

    args = build_parser().parse_args(argv)
    # every command that extracts (serve, db import, bench) extracts faster (vision.alloc)
    tune_for_frames()
    try:
        with _terminate_as_interrupt():
            rc = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe raises here, where it is caught, not at exit
        return rc
    except DatabaseBusyError as err:  # before RobotdError, its parent
        print(f"offload: error: {err}", file=sys.stderr)
        return EXIT_BUSY
    except RobotdError as err:
        from vision.db_file import is_full

        print(f"offload: error: {err}", file=sys.stderr)
        return 1 if is_full(err) else 2  # a full disk: the system refused, not the command
    except KeyboardInterrupt:
        print("offload: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # `offload db stats --json | head`: the reader has what it wanted. Quiet, 141 (as a
        # shell reports SIGPIPE), as robotctl; stdout pointed at devnull so the
        # interpreter's flush at exit cannot raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as err:  # after RobotdError: some of its children are OSErrors too
        print(f"offload: error: {os_message(err)}", file=sys.stderr)
        return 1
    except sqlite3.OperationalError as err:
        # locked, read-only, unopenable, full, I/O error: the file's state, not a bug
        # (vision.database translates what it expects; this is the backstop)
        from vision.db_file import is_busy

        db = getattr(args, "db", None)  # the file of a command that has one
        where = f"{db}: " if isinstance(db, Path) else ""
        print(f"offload: error: {where}{err}", file=sys.stderr)
        return EXIT_BUSY if is_busy(err) else 1
    except Exception as err:
        zmq = sys.modules.get("zmq")  # not imported: the error cannot be ZeroMQ's
        if zmq is None or not isinstance(err, zmq.ZMQError):
            raise  # a bug: its traceback
        why = str(err) if err.errno is None else zmq.strerror(err.errno)  # without the address
        print(f"offload: error: ZeroMQ: {why}", file=sys.stderr)
        return 1


@contextlib.contextmanager
def _terminate_as_interrupt() -> Iterator[None]:
    """While a command runs, SIGTERM (`kill`, a job runner's timeout) unwinds as Ctrl-C
    does, so what a command was writing is cleaned up as it is on Ctrl-C (a render's or a
    report's hidden folder removed, a transaction rolled back) instead of left half-written.
    `offload serve` and `pool` set their own handlers (a clean stop). The previous handler
    comes back after."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be set from the main thread
        return

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def os_message(err: OSError) -> str:
    """An OSError as "FILE: reason" (or "FILE -> OTHER: reason"), or its text."""
    if not err.strerror:
        return str(err)
    names = [str(n) for n in (err.filename, err.filename2) if n is not None]
    return f"{' -> '.join(names)}: {err.strerror}" if names else err.strerror


if __name__ == "__main__":
    sys.exit(main())
