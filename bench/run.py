"""`make bench`: the benchmarks, results as JSON (bench/results/*.json) and tables.

1. Place recognition on ZInD's real panoramas (leave-one-visit-out, and leave-one-place-out:
   a robot in a place never taught; `thesis` and `default`, unpruned and pruned, and
   `cautious` pruned; `default` and `cautious` pruned again with the queries' frames taken
   coarse first, as `robotctl sweep --coarse 30` turns), where ../shared/data/zind (or
   $PLACEREC_ZIND) exists: one tour, or a folder of tours (ZInD's 000, 001, ...), each
   home benched on its own (one that cannot be is named with why, the others benched all
   the same, and the run exits 1).
2. The thesis's experiments on thesis-like 4-visit renders of ZInD (k-fold over visits
   A-D, robustness on the later visit E), where ZInD exists.
3. The same as 1 on the embedded demo world (always).
4. The renderer's parallax check (bench.parallax), the offload link (bench.offload_bench),
   a learn's cost to the worker's HNSW graph as the database grows (bench.learn_index),
   and sweeps robotd turns on the sim base, one step at a time and coarse first, taught and
   untaught (bench.robot_sweeps).
``--thesis`` (`make bench-thesis`) runs 2 alone, ``--real`` (`make bench-real`) 1 alone
(another home's rooms, or a folder of homes, in minutes per home rather than the half hour
of everything). bench/results/timing.json holds the
seconds of every phase (import, render, benchmark). Rendered datasets are cached under
bench/cache/, a tour's under a key of its path and annotations, so another home put at
the same path is imported and rendered afresh (ZInD images never enter the repository).
ZInD frames are rendered at 320x240: a 48.8 deg view of a 2048-pixel panorama holds about
280 pixels of detail, so larger frames would only be upsampled.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any, Literal, TypeVar

from rich.console import Console

from hal.world.dataset_render import RenderOptions, render_dataset
from hal.world.manifest import load_world
from hal.world.render import CameraModel
from hal.world.zind import import_zind, zind_dir, zind_tours
from vision.alloc import tune_for_frames
from vision.bench import pool, run_benchmark
from vision.bench_plots import write_report
from vision.bench_table import print_table

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
CACHE = HERE / "cache"
SIZE = (320, 240)
COARSE_DEG = 30.0  # the coarse-first sweep benched beside the one-step one (robotd.order)
# frames of a run timed (vision.bench.run_protocol): 72, `offload bench`'s default, could
# not tell a 1 ms change of the worker's 6 ms from a 2-core machine's noise
BENCH_TIMED_FRAMES = 360
WORKERS = os.cpu_count() or 1  # render processes
console = Console()
T = TypeVar("T")


class Phases:
    """Wall-clock seconds of each named phase, in the order they ran."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def run(self, name: str, fn: Callable[[], T]) -> T:
        t0 = time.perf_counter()
        out = fn()
        self.seconds[name] = round(time.perf_counter() - t0, 1)
        console.print(f"[dim]{name}: {self.seconds[name]:.0f} s[/dim]")
        return out


def dataset(
    phases: Phases, world_dir: Path | str, name: str, mode: Literal["real", "thesis"]
) -> Path:
    """Render (once) the world into a dataset folder under bench/cache (`name` keys it)."""
    out = CACHE / f"{name}-{mode}-{SIZE[0]}x{SIZE[1]}"
    if not (out / "dataset.json").exists():
        opts = RenderOptions(mode=mode, camera=CameraModel(*SIZE), seed=0)
        world = load_world(world_dir)
        phases.run(
            f"{name}-{mode} render", lambda: render_dataset(world, out, opts, workers=WORKERS)
        )
    return out


def bench(phases: Phases, ds: Path, name: str, protocols: list[str]) -> dict[str, Any]:
    def both() -> dict[str, Any]:
        # the folds' graphs built by the first runs are read by the later (vision.bench
        # fold_graph): the pruned database's by four configurations. On disk beside the
        # renders, not in a /tmp that may be memory (ZInD's: 700 MB)
        CACHE.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix="graphs-", dir=CACHE) as graphs:
            run = partial(
                run_benchmark,
                ds,
                protocols=protocols,
                timed_frames=BENCH_TIMED_FRAMES,
                graphs=Path(graphs),
            )
            result = run(("thesis", "default"), pruned=(False, True))
            # cautious differs from default only in when it decides: its own (pruned) database
            extra = run(("cautious",), pruned=(True,))
            coarse = run(("default", "cautious"), pruned=(True,), coarse_deg=COARSE_DEG)
        for more in (extra, coarse):
            result["configs"] += more["configs"]
            result["extract_seconds"] += more["extract_seconds"]
        return result

    result = phases.run(f"{name} bench", both)
    result["seconds"] = phases.seconds[f"{name} bench"]
    report(result, name)
    return result


def report(result: dict[str, Any], name: str) -> None:
    print_table(result)
    (RESULTS / f"{name}.json").write_text(json.dumps(result, indent=1))
    write_report(result, RESULTS / name)


def zind_tours_here() -> list[tuple[str, str, Path]]:
    """(result name, cache name, tour folder) of every ZInD tour; none where ZInD is
    absent. A lone tour's results are `zind-*`, a folder of tours' `zind-<tour>-*`; the
    cache name keys the tour's path and annotations."""
    tours = zind_tours(zind_dir())
    out = []
    for tour in tours:
        digest = hashlib.sha256(str(tour.resolve()).encode())
        digest.update((tour / "zind_data.json").read_bytes())
        name = "zind" if len(tours) == 1 else f"zind-{tour.name}"
        out.append((name, f"{name}-{digest.hexdigest()[:10]}", tour))
    return out


def zind_world(phases: Phases, name: str, cache: str, tour: Path) -> Path:
    """The tour imported (once) as a world under bench/cache."""
    world = CACHE / f"{cache}-world"
    if not (world / "world.json").exists():
        phases.run(f"{name} import", lambda: import_zind(tour, world))
    return world


def bench_homes(
    phases: Phases, tours: list[tuple[str, str, Path]], modes: tuple[str, ...]
) -> tuple[dict[str, list[dict[str, Any]]], dict[str, str]]:
    """Every home's results by mode (real, thesis: those in `modes`), and the homes that
    could not be benched with why: one home that cannot be imported, rendered or benched
    must not cost a folder of homes the others' results (the run fails at the end, naming
    it)."""
    homes: dict[str, list[dict[str, Any]]] = {mode: [] for mode in modes}
    failed: dict[str, str] = {}  # what (a home's folder): why
    for name, cache, tour in tours:
        try:
            world = zind_world(phases, name, cache, tour)
            if "real" in modes:
                ds = dataset(phases, world, cache, "real")
                homes["real"].append(bench(phases, ds, f"{name}-real", ["loo", "lopo"]))
            if "thesis" in modes:
                ds = dataset(phases, world, cache, "thesis")
                runs = ["kfold", "robustness"]
                homes["thesis"].append(bench(phases, ds, f"{name}-thesis", runs))
        except Exception as err:  # named, and the run fails at its end
            failed[str(tour)] = f"{type(err).__name__}: {err}"
            console.print(f"[red]{tour}: not benched: {failed[str(tour)]}[/red]")
    return homes, failed


def main(argv: list[str] | None = None) -> int:
    # argparse: `--help` prints this rather than starting a half-hour run, and a mistyped
    # flag is an error rather than ignored
    parser = argparse.ArgumentParser(
        prog="python -m bench.run", description=(__doc__ or "").split("\n\n")[0]
    )
    only = parser.add_mutually_exclusive_group()
    only.add_argument(
        "--thesis",
        action="store_true",
        help="only the thesis's experiments on thesis-like renders (make bench-thesis)",
    )
    only.add_argument(
        "--real",
        action="store_true",
        help="only ZInD's real panoramas, every home (make bench-real: a folder of homes)",
    )
    args = parser.parse_args(argv)
    tours = zind_tours_here()
    if args.real and not tours:
        parser.error(f"--real: no ZInD tour in {zind_dir()} (set PLACEREC_ZIND)")
    if not tours:  # said once: --real is refused above, not skipped
        console.print(
            f"[yellow]skipping the ZInD benchmarks: no ZInD at {zind_dir()} "
            "(set PLACEREC_ZIND)[/yellow]"
        )
    tune_for_frames()  # as `offload serve` runs (vision.alloc)
    RESULTS.mkdir(parents=True, exist_ok=True)
    CACHE.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    phases = Phases()
    modes = ("thesis",) if args.thesis else ("real",) if args.real else ("real", "thesis")
    everything = len(modes) == 2
    homes, failed = bench_homes(phases, tours, modes)
    for mode, results in homes.items():
        if len(results) > 1:  # a folder of homes: every home's queries together
            report(pool(results, f"ZInD, {len(results)} homes ({mode})"), f"zind-all-{mode}")
    if everything:
        bench(phases, dataset(phases, "demo", "demo", "real"), "demo-real", ["loo", "lopo"])
        modules = (
            "bench.parallax",
            "bench.offload_bench",
            "bench.learn_index",
            "bench.robot_sweeps",
        )
        for module in modules:
            done = phases.run(module, partial(subprocess.run, [sys.executable, "-m", module]))
            if done.returncode:
                failed[module] = f"exited {done.returncode} (its output above)"
    total = round(time.perf_counter() - started, 1)
    name = "timing.json" if everything else f"timing-{modes[0]}.json"
    timing = {"phases": phases.seconds, "total": total, "failed": failed}
    (RESULTS / name).write_text(json.dumps(timing, indent=1))
    console.print(f"bench finished in {total:.0f} s; results in {RESULTS}")
    for what, why in failed.items():
        console.print(f"[red]not benched: {what}: {why}[/red]")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
