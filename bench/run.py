"""`make bench`: the benchmarks, results as JSON (bench/results/*.json) and tables.

1. Place recognition on ZInD's real panoramas (leave-one-visit-out; `thesis` and
   `default`, unpruned and pruned), where ../shared/data/zind exists.
2. The same on the embedded demo world (always).
3. The renderer's parallax check (bench.parallax) and the offload link (bench.offload_bench).
`make bench-thesis` (``--thesis``) runs the thesis-like 4-visit renders of ZInD instead
(k-fold A-D and the robustness visit E): about 16 minutes on 2 cores, so it is apart.
Rendered datasets are cached under bench/cache/ (ZInD images never enter the repository).
ZInD frames are rendered at 320x240: a 48.8 deg view of a 2048-pixel panorama holds about
280 pixels of detail, so larger frames would only be upsampled.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from rich.console import Console

from hal.world.dataset_render import RenderOptions, render_dataset
from hal.world.manifest import load_world
from hal.world.render import CameraModel
from hal.world.zind import import_zind, zind_dir
from vision.bench import run_benchmark
from vision.bench_report import print_table, write_report

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
CACHE = HERE / "cache"
console = Console()


def dataset(world_dir: Path | str, name: str, mode: str, size: tuple[int, int]) -> Path:
    """Render (once) the world into a dataset folder under bench/cache."""
    out = CACHE / f"{name}-{mode}-{size[0]}x{size[1]}"
    if (out / "dataset.json").exists():
        return out
    world = load_world(world_dir)
    render_dataset(world, out, RenderOptions(mode=mode, camera=CameraModel(*size), seed=0))
    return out


def bench(ds: Path, name: str, protocols: list[str]) -> dict:
    t0 = time.perf_counter()
    result = run_benchmark(ds, ("thesis", "default"), protocols, (False, True))
    result["seconds"] = time.perf_counter() - t0
    print_table(result)
    (RESULTS / f"{name}.json").write_text(json.dumps(result, indent=1))
    write_report(result, RESULTS / name)
    return result


def main(argv: list[str] | None = None) -> int:
    thesis = "--thesis" in (sys.argv[1:] if argv is None else argv)
    RESULTS.mkdir(parents=True, exist_ok=True)
    CACHE.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    done: dict[str, float] = {}
    zind = zind_dir()
    if (zind / "zind_data.json").exists():
        world = CACHE / "zind-world"
        if not (world / "world.json").exists():
            import_zind(zind, world)
        if thesis:
            bench(
                dataset(world, "zind", "thesis", (320, 240)), "zind-thesis", ["kfold", "robustness"]
            )
            done["zind-thesis"] = time.perf_counter() - started
        else:
            bench(dataset(world, "zind", "real", (320, 240)), "zind-real", ["loo"])
            done["zind-real"] = time.perf_counter() - started
    else:
        console.print(
            f"[yellow]skipping the ZInD benchmarks: no ZInD at {zind} (set PLACEREC_ZIND)[/yellow]"
        )
    if thesis:
        return _finish(done, started)
    bench(dataset("demo", "demo", "real", (320, 240)), "demo-real", ["loo"])
    done["demo-real"] = time.perf_counter() - started
    for module in ("bench.parallax", "bench.offload_bench"):
        subprocess.run([sys.executable, "-m", module], check=True)
        done[module] = time.perf_counter() - started
    return _finish(done, started)


def _finish(done: dict[str, float], started: float) -> int:
    name = "timing-thesis.json" if "zind-thesis" in done else "timing.json"
    (RESULTS / name).write_text(json.dumps(done, indent=1))
    console.print(f"bench finished in {time.perf_counter() - started:.0f} s; results in {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
