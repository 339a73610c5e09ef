"""`offload bench DATASET`: the thesis's experiments for named configurations."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from offload.cli_paths import check_writable
from robotd.errors import ConfigError
from vision.config import SPEC_HELP


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    b = sub.add_parser("bench", help="run the benchmark on a dataset folder")
    b.add_argument("dataset", type=Path)
    b.add_argument(
        "--config",
        default="thesis,default",
        help="comma-separated; each a " + SPEC_HELP + " (default: thesis,default)",
    )
    b.add_argument(
        "--protocol",
        default="loo",
        help="comma-separated: loo (leave-one-visit-out), lopo (leave-one-place-out: "
        "every place's visits with the place untaught), kfold, robustness (default: loo)",
    )
    b.add_argument(
        "--db",
        choices=("both", "unpruned", "pruned"),
        default="both",
        help="run each protocol with the unpruned database, the pruned one or both (default: both)",
    )
    b.add_argument(
        "--coarse",
        type=float,
        default=0.0,
        metavar="DEG",
        help="take each query's frames coarse first, every DEG deg round, then in between, "
        "as `robotctl sweep --coarse DEG` turns (robotd.order); 0 = one step at a time",
    )
    b.add_argument(
        "--timed-frames",
        type=int,
        metavar="N",
        help="frames of each run timed as a worker spends them, spread over the run, each "
        "read and extracted again (default: 72, vision.bench.TIMED_FRAMES; make bench "
        "times 360: more is steadier on a busy machine); 0 times none: the table then has "
        "no time columns and the JSON's times are null",
    )
    b.add_argument("--json", type=Path, help="write the full results as JSON here")
    b.add_argument("--report", type=Path, help="write PNG plots into this folder")
    b.set_defaults(func=_bench)


def _bench(args: argparse.Namespace) -> int:
    from vision.bench import TIMED_FRAMES, run_benchmark
    from vision.bench_report import print_table, unplotted, write_report

    # refused before a minutes-long run, not after it
    if args.timed_frames is not None and args.timed_frames < 0:
        raise ConfigError(f"--timed-frames {args.timed_frames}: expected 0 or more frames")
    if args.json is not None:
        if args.json.is_dir():
            raise ConfigError(f"--json {args.json}: a folder; give the file to write")
        check_writable("--json", args.json, args.json.parent)
    if args.report is not None:
        if args.report.exists() and not args.report.is_dir():
            raise ConfigError(f"--report {args.report}: a file; give a folder for the plots")
        check_writable("--report", args.report, args.report)
    result = run_benchmark(
        args.dataset,
        configs=[c.strip() for c in args.config.split(",") if c.strip()],
        protocols=[p.strip() for p in args.protocol.split(",") if p.strip()],
        pruned={"both": (False, True), "unpruned": (False,), "pruned": (True,)}[args.db],
        coarse_deg=args.coarse,
        timed_frames=TIMED_FRAMES if args.timed_frames is None else args.timed_frames,
        # on stderr: stdout is the table (and a pipe's, `> results.txt`)
        status=lambda line: print(f"offload bench: {line}", file=sys.stderr, flush=True),
    )
    print_table(result)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        # whole or not at all: written beside it, then renamed over it
        partial = args.json.with_name(f".{args.json.name}.partial-{os.getpid()}")
        try:
            partial.write_text(json.dumps(result, indent=1))
            partial.replace(args.json)
        finally:
            partial.unlink(missing_ok=True)
        print(f"wrote {args.json}")
    if args.report:
        files = write_report(result, args.report)
        empty = unplotted(result)
        if files:
            print(f"wrote {len(files)} plots to {args.report}")
        if empty:
            # said, not drawn as empty axes (nor a crash after the whole run)
            print(f"no plots for {', '.join(empty)}: no queries")
    return 0
