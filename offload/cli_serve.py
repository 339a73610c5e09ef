"""`offload serve`, `offload pool`, `offload keys`: run the worker, the pool broker, make keys.

    offload keys init keys/                    # worker + robot key pairs
    offload serve --db places.sqlite --bind tcp://0.0.0.0:5555 --keys keys/
    offload pool --frontend tcp://*:5555 --backend tcp://*:5556 --keys keys/
    offload serve --db places.sqlite --connect tcp://broker:5556 --keys keys/

Secure by default: without --keys a worker or broker refuses to start unless --insecure.
SIGTERM and SIGINT stop the loop cleanly (signal handlers only set a flag).
"""

from __future__ import annotations

import argparse
import math
import re
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path

from offload.logs import LEVELS
from robotd.errors import ConfigError
from vision.config import SPEC_HELP
from vision.dataset import MAX_PIXELS


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add serve, pool and keys to `sub`."""
    p = sub.add_parser("serve", help="run an offload worker (SIFT, matching, scoring)")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--bind", help="serve robots directly, e.g. tcp://0.0.0.0:5555")
    where.add_argument("--connect", help="join a pool broker's backend, e.g. tcp://broker:5556")
    p.add_argument("--db", required=True, type=Path, help="keypoint database (SQLite; created)")
    p.add_argument("--config", default="default", help=SPEC_HELP + " (default: default)")
    p.add_argument(
        "--max-image-mb", type=positive(float), default=4.0, help="largest image part (MB)"
    )
    p.add_argument(
        "--max-pixels",
        type=positive(int),
        default=MAX_PIXELS,
        help=f"largest frame, width x height (default: 1920x1080 = {MAX_PIXELS})",
    )
    p.add_argument(
        "--max-learn-mb",
        type=positive(float),
        default=512.0,
        help="learn frames held in memory, all sweeps together (MB; default 512)",
    )
    p.add_argument(
        "--max-sweeps",
        type=positive(int),
        default=64,
        help="sweeps held in memory at once, all robots together; beyond, a finished one "
        "(else the least recently used of the robot holding the most) is dropped and its "
        "robot replays it (default 64)",
    )
    p.add_argument(
        "--name",
        type=worker_name_arg,
        default=None,
        help="this worker's name in its replies and in a pool broker's lines, kept across "
        "restarts (letters, digits, . - _; default: HOST-PID, new at each start)",
    )
    p.add_argument(
        "--heartbeat-s", type=positive(float), default=1.0, help="pool heartbeat interval"
    )
    p.add_argument(
        "--no-graph-file",
        action="store_true",
        help="build the search graph at every start instead of keeping it in DB-hnsw "
        "(a file about the size of the database's keypoints, rebuilt when it does not fit)",
    )
    _security_args(p)
    p.set_defaults(func=_serve)

    p = sub.add_parser("pool", help="run a sticky load balancer in front of several workers")
    p.add_argument("--frontend", default="tcp://*:5555", help="where robots connect")
    p.add_argument("--backend", default="tcp://*:5556", help="where workers connect")
    p.add_argument("--heartbeat-s", type=positive(float), default=1.0, help="heartbeat interval")
    p.add_argument(
        "--liveness",
        type=positive(int),
        default=10,
        help="missed heartbeats before a worker is dropped",
    )
    _security_args(p)
    p.set_defaults(func=_pool)

    p = sub.add_parser("keys", help="CURVE key pairs for workers and robots")
    ks = p.add_subparsers(dest="keys_command", required=True, metavar="ACTION")
    q = ks.add_parser("init", help="make the worker key pair and robot key pairs in DIR")
    q.add_argument("dir", type=Path)
    q.add_argument(
        "--robot", action="append", default=None, help="robot name (repeatable; default: robot)"
    )
    q.set_defaults(func=_keys_init)
    q = ks.add_parser(
        "add",
        help="make and authorise another robot's key pair (running workers accept it in ~2 s)",
    )
    q.add_argument("dir", type=Path)
    q.add_argument("name")
    q.set_defaults(func=_keys_add)
    q = ks.add_parser("show", help="list the keys in DIR and which robots are authorised")
    q.add_argument("dir", type=Path)
    q.set_defaults(func=_keys_show)
    q = ks.add_parser(
        "revoke",
        help="stop serving a robot: remove its key from DIR/robots/ (its pair is kept)",
        description="Remove robot NAME's key from DIR/robots/ (and any copy there holding "
        "it). Running workers and pool brokers refuse it within about 2 s, its open "
        "connection too: its requests go unanswered. NAME.key and NAME.key_secret stay in "
        "DIR: copy NAME.key into DIR/robots/ to authorise it again.",
    )
    q.add_argument("dir", type=Path, metavar="DIR")
    q.add_argument("name", metavar="NAME")
    q.set_defaults(func=_keys_revoke)


def positive(kind: type[float] | type[int]) -> Callable[[str], float]:
    """An argparse type: a finite number above 0 of `kind`."""

    def parse(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not (math.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"{text!r}: must be above 0")
        return value

    return parse


# a worker's name is its ZeroMQ identity behind a pool (at most 255 bytes, never starting
# with a zero byte) and is shown in robotctl and in logs: printable, short, no spaces
_WORKER_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


def worker_name_arg(text: str) -> str:
    """An argparse type: a worker's name (`--name`), 1 to 64 letters, digits, . - _,
    beginning with a letter or digit."""
    if not _WORKER_NAME.fullmatch(text):
        raise argparse.ArgumentTypeError(
            f"{text!r}: a worker name is 1 to 64 letters, digits, '.', '-' or '_', "
            "beginning with a letter or digit (e.g. laptop-1)"
        )
    return text


def _security_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--keys", type=Path, help="key folder from `offload keys init` (CURVE)")
    g.add_argument("--insecure", action="store_true", help="no encryption, anyone may connect")
    p.add_argument("--log-level", type=str.lower, choices=list(LEVELS), default="info")
    p.add_argument("--json-logs", action="store_true", default=None, help="JSON logs even on a tty")


def _setup(args: argparse.Namespace) -> threading.Event:
    from offload.logs import configure_logging

    configure_logging(args.log_level, json=args.json_logs)
    if args.keys is None and not args.insecure:
        raise ConfigError(
            "no --keys DIR given: make keys with `offload keys init DIR` and pass "
            "--keys DIR, or pass --insecure to serve unauthenticated robots"
        )
    if args.keys is not None:
        _check_keys_dir(args.keys)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def _check_keys_dir(d: Path) -> None:
    """`--keys` names the folder `offload keys init` made, not a file or sub-folder of it
    (keys/worker.key, keys/robots), whose errors would name a path under it
    (`keys/worker.key/robots: it is a file`). Raises ConfigError."""
    from offload.keys import ROBOTS_DIR, WORKER, WORKERS_DIR

    if not d.exists():
        problem = "does not exist"
    elif not d.is_dir():
        problem = "is a file, not a folder"
    elif not (d / f"{WORKER}.key_secret").exists():
        problem = f"holds no {WORKER}.key_secret"
    else:
        return
    raise ConfigError(
        f"--keys {d} {problem}: give the folder `offload keys init DIR` made (it holds "
        f"{WORKER}.key_secret, {ROBOTS_DIR}/ and {WORKERS_DIR}/)"
    )


def _serve(args: argparse.Namespace) -> int:
    from offload.endpoints import check_endpoint
    from offload.keys import load_keypair
    from offload.pool_worker import serve_connect
    from offload.transport import max_message_bytes, router, serve_on
    from offload.worker import Worker
    from offload.worker_frames import read_only_here
    from vision.config import changed_settings, preset
    from vision.hnsw_file import graph_path

    stop = _setup(args)
    config = preset(args.config)
    max_image_bytes = int(args.max_image_mb * 2**20)

    def worker() -> Worker:
        w = Worker(
            args.db,
            config,
            name=args.name,
            max_sweeps=int(args.max_sweeps),
            max_image_bytes=max_image_bytes,
            max_pixels=int(args.max_pixels),
            max_learn_bytes=int(args.max_learn_mb * 2**20),
            # a field of view given is the camera's; else the stored sweeps say it
            camera_auto="votes.hfov_deg" not in changed_settings(args.config),
            graph_file=None if args.no_graph_file else graph_path(args.db),
        )
        if w.db.read_only:  # besides the log's db_read_only: whoever started it sees it
            print(f"offload: warning: {read_only_here(args.db)}", file=sys.stderr)
        return w

    if args.bind:
        # bound, its keys read, before the database is opened: a port in use or a bad key
        # file is refused with no database file made
        most = max_message_bytes(max_image_bytes)
        with router(args.bind, args.keys, args.insecure, most) as (s, robots):
            w = worker()
            try:
                serve_on(w, s, robots, stop)
            finally:
                w.close()
        return 0
    check_endpoint(args.connect, bind=False)
    if args.keys is not None:
        load_keypair(args.keys / "worker")  # refused by name before the database is opened
    w = worker()
    try:
        serve_connect(
            w, args.connect, args.keys, args.insecure, stop=stop, heartbeat_s=args.heartbeat_s
        )
    finally:
        w.close()
    return 0


def _pool(args: argparse.Namespace) -> int:
    from offload.pool import Broker

    stop = _setup(args)
    Broker(
        args.frontend,
        args.backend,
        args.keys,
        args.insecure,
        heartbeat_s=args.heartbeat_s,
        liveness=int(args.liveness),
    ).run(stop)
    return 0


def _keys_init(args: argparse.Namespace) -> int:
    from offload.keys import init_keys

    for path in init_keys(args.dir, tuple(args.robot or ["robot"])):
        print(path)
    print(
        f"copy {args.dir / 'worker.key'} and a robot's NAME.key_secret to the robot",
        file=sys.stderr,
    )
    return 0


def _keys_add(args: argparse.Namespace) -> int:
    from offload.keys import add_robot

    for path in add_robot(args.dir, args.name):
        print(path)
    print("running workers and pool brokers accept it within about 2 s", file=sys.stderr)
    return 0


def _keys_revoke(args: argparse.Namespace) -> int:
    from offload.keys import revoke_robot

    for path in revoke_robot(args.dir, args.name):
        print(f"removed {path}")
    said = f"running workers and pool brokers refuse {args.name} within about 2 s"
    pair = args.dir / f"{args.name}.key"
    if pair.is_file():
        said += f"; its pair is kept: copy {pair} into {args.dir / 'robots'} to authorise it again"
    print(said, file=sys.stderr)
    return 0


def _keys_show(args: argparse.Namespace) -> int:
    from offload.keys import describe_keys

    rows, bad = describe_keys(args.dir)
    for name, public, note in rows:
        print(f"{name:20s} {public.decode()} {note}".rstrip())
    if bad:
        raise ConfigError("; ".join(bad))
    return 0
