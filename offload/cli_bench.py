"""`offload bench DATASET`: the thesis's experiments for named configurations."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vision.config import SPEC_HELP


def register(sub: argparse._SubParsersAction) -> None:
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
        "every place's visits with the place untaught), kfold, robustness",
    )
    b.add_argument("--db", choices=("both", "unpruned", "pruned"), default="both")
    b.add_argument(
        "--coarse",
        type=float,
        default=0.0,
        metavar="DEG",
        help="take each query's frames coarse first, every DEG deg round, then in between, "
        "as `robotctl sweep --coarse DEG` turns (robotd.order); 0 = one step at a time",
    )
    b.add_argument("--json", type=Path, help="write the full results as JSON here")
    b.add_argument("--report", type=Path, help="write PNG plots into this folder")
    b.set_defaults(func=_bench)


def _bench(args: argparse.Namespace) -> int:
    from vision.bench import run_benchmark
    from vision.bench_report import print_table, write_report

    result = run_benchmark(
        args.dataset,
        configs=[c.strip() for c in args.config.split(",") if c.strip()],
        protocols=[p.strip() for p in args.protocol.split(",") if p.strip()],
        pruned={"both": (False, True), "unpruned": (False,), "pruned": (True,)}[args.db],
        coarse_deg=args.coarse,
    )
    print_table(result)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))
        print(f"wrote {args.json}")
    if args.report:
        files = write_report(result, args.report)
        print(f"wrote {len(files)} plots to {args.report}")
    return 0
