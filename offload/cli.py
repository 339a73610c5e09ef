"""`offload`: the laptop-side command line (database, datasets, benchmark, worker, keys).

Each command group lives in its own module with a `register(subparsers)` function, so the
heavy imports (OpenCV, faiss, ZeroMQ) happen only when that command runs.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from robotd.errors import RobotdError

# One module a command group; each defines register(subparsers).
_GROUPS = (
    "offload.cli_db",  # offload db import|stats|prune
    "offload.cli_dataset",  # offload dataset render, offload world ...
    "offload.cli_bench",  # offload bench
    "offload.cli_serve",  # offload serve, offload pool, offload keys
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="offload", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in _GROUPS:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from vision.alloc import tune_for_frames

    args = build_parser().parse_args(argv)
    # every command that extracts (serve, db import, bench) extracts faster (vision.alloc)
    tune_for_frames()
    try:
        return int(args.func(args) or 0)
    except RobotdError as err:
        print(f"offload: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("offload: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
