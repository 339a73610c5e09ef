"""`offload bench DATASET`: the thesis's experiments for named configurations."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import Any

from offload.cli_paths import check_writable
from offload.cli_serve import positive
from robotd.errors import ConfigError
from vision.config import SPEC_HELP
from vision.dataset import MAX_PIXELS


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    b = sub.add_parser("bench", help="run the benchmark on a dataset folder")
    b.add_argument("dataset", type=Path)
    b.add_argument(
        "--config",
        default="thesis,default",
        help="comma-separated; each a "
        + SPEC_HELP
        + ", or one taken coarse first as NAME@coarseDEG (default@coarse30: beside default, "
        "both sweep orders in one run) (default: thesis,default; thesis takes ten or more "
        "times default's time)",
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
    b.add_argument(
        "--max-pixels",
        type=positive(int),
        default=MAX_PIXELS,
        help="largest frame, width x height, as offload serve's (default: 1920x1080 = "
        f"{MAX_PIXELS}): a larger one is refused before anything is extracted",
    )
    b.add_argument("--json", type=Path, help="write the full results as JSON here")
    b.add_argument("--report", type=Path, help="write PNG plots into this folder")
    b.set_defaults(func=_bench)


def _bench(args: argparse.Namespace) -> int:
    from vision.bench import TIMED_FRAMES, run_benchmark
    from vision.bench_plots import unplotted, write_report
    from vision.bench_table import print_table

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
    with Ticker.for_stderr() as ticker:
        result = run_benchmark(
            args.dataset,
            configs=[c.strip() for c in args.config.split(",") if c.strip()],
            protocols=[p.strip() for p in args.protocol.split(",") if p.strip()],
            pruned={"both": (False, True), "unpruned": (False,), "pruned": (True,)}[args.db],
            coarse_deg=args.coarse,
            timed_frames=TIMED_FRAMES if args.timed_frames is None else args.timed_frames,
            # on stderr: stdout is the table (and a pipe's, `> results.txt`)
            status=lambda line: print(f"offload bench: {line}", file=sys.stderr, flush=True),
            progress=ticker,
            max_pixels=int(args.max_pixels),
            raise_pixels_with="--max-pixels N",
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


# a line of progress at most this often where stderr is not a terminal (a log, a pipe)
PLAIN_EVERY_S = 10.0


class Ticker:
    """`run_benchmark`'s progress (`vision.bench.Progress`): on a terminal, a bar with the
    count done and the time left; elsewhere (a log, `2> bench.err`) a line at most every
    `every_s` seconds, `offload bench: default loo (1/4): 12/48 queries in 40 s, about 2
    min left`, the estimate from the pace so far. A context manager: the bar is gone when
    it closes. `clock` (seconds) and `write` (a line) are for tests."""

    def __init__(
        self,
        terminal: bool,
        every_s: float = PLAIN_EVERY_S,
        clock: Callable[[], float] = time.monotonic,
        write: Callable[[str], None] | None = None,
    ) -> None:
        self._every_s, self._clock = every_s, clock
        self._write = write or (lambda line: print(line, file=sys.stderr, flush=True))
        self._what: str | None = None
        self._start = self._last = 0.0
        self._bar: Any = None
        self._task: Any = None
        if terminal:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self._bar = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[unit]}"),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                transient=True,
                console=Console(stderr=True),
            )

    @classmethod
    def for_stderr(cls) -> Ticker:
        """A bar where stderr is a terminal (not a dumb one), lines otherwise."""
        from rich.console import Console

        console = Console(stderr=True)
        return cls(console.is_terminal and not console.is_dumb_terminal)

    def __enter__(self) -> Ticker:
        if self._bar is not None:
            self._bar.start()
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        err: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._bar is not None:
            self._bar.stop()

    def __call__(self, what: str, done: int, total: int, unit: str) -> None:
        now = self._clock()
        if what != self._what:  # a new stage: its own pace
            self._what, self._start, self._last = what, now, now
            if self._bar is not None:
                if self._task is not None:
                    self._bar.remove_task(self._task)
                self._task = self._bar.add_task(what, total=total, unit=unit)
        if self._bar is not None:
            self._bar.update(self._task, completed=done, total=total)
            return
        if done < total and now - self._last >= self._every_s:
            self._last = now
            self._write(
                f"offload bench: {what}: {done}/{total} {unit} {self.pace(now, done, total)}"
            )

    def pace(self, now: float, done: int, total: int) -> str:
        """'in 40 s, about 2 min 10 s left': the time so far and what the pace gives."""
        spent = now - self._start
        said = f"in {_duration(spent)}"
        if done <= 0:
            return said
        return f"{said}, about {_duration(spent / done * (total - done))} left"


def _duration(seconds: float) -> str:
    """45 s, 2 min 10 s, 1 h 5 min: rounded as an estimate is worth."""
    s = round(seconds)
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60} s" if s < 600 else f"{round(s / 60)} min"
    hours, minutes = divmod(round(s / 60), 60)
    return f"{hours} h {minutes} min"
