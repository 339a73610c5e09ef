"""Render a world into a sweep dataset: DATASET/<place>/<visit>/<heading>.jpg (DESIGN.md).

Two modes:
- ``real``: every panorama is a visit (named by its id), swept in 36 headings of 10 deg in
  the panorama's own frame (heading 0 = its middle column), rotation only. A place with
  one panorama is a distractor (one visit).
- ``thesis``: the thesis's protocol. Per place, visits A-D stand at random displacements
  within 0.3 m of the reference panorama, start at a random heading, turn with rotation
  error, tilt and photometric imperfections, rendered with parallax from the layout; a
  later visit E does the same after an environment change (lighting, objects). A place
  without a layout (ZInD panoramas taken from outside their room) cannot be displaced:
  its visits stand at the reference panorama (rotation only, truth says so).

Each visit folder also gets ``truth.json``: where the visit truly stood (offset from the
place's reference panorama, world axes, metres; and `world_x_m`, `world_y_m` absolute)
and the true heading of every frame in the reference panorama's frame
(``start_heading_deg``, ``headings_deg``), so a benchmark can measure heading error.
File names are the nominal headings in the visit's own frame. DATASET/dataset.json
summarises the run. Places can be rendered in parallel processes (`workers`): every
random draw is seeded per place and visit, so the files are the same byte for byte.
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing
import os
import shutil
import zlib
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from itertools import repeat
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from hal.world.envchange import EnvChange, apply_env_change
from hal.world.imperfect import Imperfections, SweepPlan, apply_photometric, plan_sweep
from hal.world.manifest import Place, World, point_in_polygon
from hal.world.render import CameraModel, ViewRenderer
from robotd.errors import DatasetError

STEPS = 36
STEP_DEG = 10.0
THESIS_VISITS = ("A", "B", "C", "D")
CHANGED_VISIT = "E"


@dataclass(frozen=True)
class RenderOptions:
    """How to render a dataset; `seed` makes every random draw repeat."""

    mode: Literal["real", "thesis"] = "real"
    camera: CameraModel = field(default_factory=CameraModel)
    seed: int = 0
    jpeg_quality: int = 90
    displacement_m: float = 0.3
    imperfections: Imperfections = field(default_factory=Imperfections)
    env_change: EnvChange = field(default_factory=EnvChange)


@dataclass
class DatasetSummary:
    """What was written: visits per place, frame count."""

    out: Path
    visits: dict[str, list[str]] = field(default_factory=dict)
    frames: int = 0


Progress = Callable[[str, int], None]  # (what was just done, frames written)


def plan_size(world: World, mode: str) -> int:
    """How many frames `render_dataset` will write (for a progress bar)."""
    if mode == "real":
        return STEPS * sum(len(p.panoramas) for p in world.places)
    return STEPS * (len(THESIS_VISITS) + 1) * len(world.places)


def render_dataset(
    world: World,
    out: Path,
    opts: RenderOptions,
    progress: Progress | None = None,
    workers: int = 1,
) -> DatasetSummary:
    """Write the dataset of `world` as the new folder `out` (or into an empty one), places
    in `workers` processes: all or nothing. Raises DatasetError (`out` a file or a folder
    not empty, thesis mode without a layout, unreadable panorama)."""
    if opts.mode == "thesis" and all(p.layout is None for p in world.places):
        raise DatasetError(
            f"{world.root}: thesis mode needs room layouts (to render displaced visits); "
            "this world has none (use --mode real)"
        )
    check_new_out(out)
    # Rendered beside `out` and renamed into place: `out` holds a whole dataset or none,
    # and a dataset.json there (which bench/run.py tests for its cache) means a whole one
    summary = DatasetSummary(out)
    with staged_out(out) as staging:
        for place_id, visits in _render_places(world, staging, opts, workers):
            for name, n in visits:
                summary.visits.setdefault(place_id, []).append(name)
                summary.frames += n
                if progress:
                    progress(f"{place_id}/{name}", n)
        _write_summary(world, staging, opts, summary)
    return summary


@contextlib.contextmanager
def staged_out(out: Path, verb: str = "render") -> Iterator[Path]:
    """A hidden folder beside `out` to write into, renamed to `out` when the block ends
    (`out` checked again first: nothing may have come there meanwhile), removed where it
    raises (Ctrl-C, SIGTERM unwound): `out` holds the whole result or nothing."""
    staging = out.with_name(f".{out.name}.partial-{os.getpid()}")
    try:
        staging.mkdir(parents=True)
        yield staging
        check_new_out(out, verb)
        if out.exists():
            out.rmdir()  # empty: the rename takes its place
        staging.rename(out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def check_new_out(out: Path, verb: str = "render") -> None:
    """Refuse an `out` that is a file or a folder with anything in it (an empty one is
    taken), as `offload db export` refuses an existing folder. Raises DatasetError whose
    hint says to `verb` into a new folder."""
    if out.is_symlink():  # the finished folder is renamed over `out`, not into a link
        raise DatasetError(f"{out}: is a symbolic link ({verb} into a new folder)")
    if out.is_dir() and not any(out.iterdir()):
        return
    if out.is_dir():
        raise DatasetError(f"{out}: already exists and is not empty ({verb} into a new folder)")
    if out.exists():
        raise DatasetError(f"{out}: already exists and is a file ({verb} into a new folder)")


def _render_places(
    world: World, out: Path, opts: RenderOptions, workers: int
) -> Iterator[tuple[str, list[tuple[str, int]]]]:
    """(place id, [(visit, frames written)]) for every place, in the world's order."""
    ids = [p.id for p in world.places]
    if workers <= 1:
        renderer = ViewRenderer(world, opts.camera)
        for pid in ids:
            yield pid, _render_place(renderer, world.place(pid), out, opts)
        return
    # spawn, not fork: the parent may already run BLAS and OpenMP threads, which a fork
    # does not carry over safely
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=context) as pool:
        done = pool.map(_render_place_alone, repeat(world), ids, repeat(out), repeat(opts))
        yield from zip(ids, done, strict=True)


def _render_place_alone(
    world: World, place_id: str, out: Path, opts: RenderOptions
) -> list[tuple[str, int]]:
    """One place in a worker process, with a renderer of its own."""
    return _render_place(ViewRenderer(world, opts.camera), world.place(place_id), out, opts)


def _render_place(
    renderer: ViewRenderer, place: Place, out: Path, opts: RenderOptions
) -> list[tuple[str, int]]:
    visits = _real_visits(place) if opts.mode == "real" else _thesis_visits(place, opts)
    return [(v.name, _render_visit(renderer, place, v, out, opts)) for v in visits]


@dataclass(frozen=True)
class _Visit:
    name: str
    pano_id: str
    dx_m: float  # offset from the place's reference panorama, world axes
    dy_m: float
    plan: SweepPlan  # headings in the reference panorama's frame
    imperfect: bool
    changed: bool
    seed: tuple[int, ...] = ()


def _real_visits(place: Place) -> list[_Visit]:
    ref = place.reference
    visits = []
    for pano in place.panoramas:
        start = (pano.yaw_deg - ref.yaw_deg) % 360.0
        heads = [round((start + k * STEP_DEG) % 360.0, 4) for k in range(STEPS)]
        plan = SweepPlan(round(start, 4), heads, 0.0, 0.0)
        visits.append(
            _Visit(pano.id, pano.id, pano.x_m - ref.x_m, pano.y_m - ref.y_m, plan, False, False)
        )
    return visits


def _thesis_visits(place: Place, opts: RenderOptions) -> list[_Visit]:
    ref = place.reference
    # Seeded per place by name, so one place's visits do not depend on the others.
    key = zlib.crc32(place.id.encode())
    visits = []
    for i, name in enumerate((*THESIS_VISITS, CHANGED_VISIT)):
        rng = np.random.default_rng([opts.seed, key, i])
        dx, dy = _displacement(rng, place, opts.displacement_m)
        plan = plan_sweep(rng, opts.imperfections, STEPS, STEP_DEG)
        renderer_pano = min(
            place.panoramas, key=lambda p: (p.x_m - ref.x_m - dx) ** 2 + (p.y_m - ref.y_m - dy) ** 2
        )
        visits.append(
            _Visit(
                name,
                renderer_pano.id,
                dx,
                dy,
                plan,
                True,
                name == CHANGED_VISIT,
                (opts.seed, key, i),
            )
        )
    return visits


def _displacement(rng: np.random.Generator, place: Place, radius_m: float) -> tuple[float, float]:
    """A uniform point in the disc of `radius_m` round the reference, inside the room."""
    ref = place.reference
    if place.layout is None:
        return 0.0, 0.0  # no depth to render a displacement with: stay at the panorama
    for _ in range(100):
        r = radius_m * math.sqrt(float(rng.random()))
        a = float(rng.uniform(0, 2 * math.pi))
        dx, dy = r * math.cos(a), r * math.sin(a)
        if point_in_polygon(ref.x_m + dx, ref.y_m + dy, place.layout.floor_polygon_m):
            return round(dx, 4), round(dy, 4)
    return 0.0, 0.0


def _render_visit(
    renderer: ViewRenderer, place: Place, visit: _Visit, out: Path, opts: RenderOptions
) -> int:
    folder = out / place.id / visit.name
    folder.mkdir(parents=True, exist_ok=True)
    ref = place.reference
    pano = place.panorama(visit.pano_id)
    rng = np.random.default_rng([*visit.seed, 99]) if visit.seed else np.random.default_rng(0)
    if visit.changed:
        img = apply_env_change(
            renderer.panorama_image(place, pano), place, pano, rng, opts.env_change
        )
        renderer.set_override(place.id, pano.id, img)
    imp = opts.imperfections.model_copy(update={"jpeg_quality": 0})
    parallax = False
    try:
        for k, true_h in enumerate(visit.plan.headings_deg):
            x, y = ref.x_m + visit.dx_m, ref.y_m + visit.dy_m
            if visit.imperfect:
                view = renderer.render(
                    place.id,
                    x,
                    y,
                    ref.yaw_deg + true_h,
                    visit.plan.pitch_deg,
                    visit.plan.roll_deg,
                    pano_id=pano.id,
                )
                image = apply_photometric(view.image, rng, imp)
            else:
                # Real mode: the panorama's own view, rotation only (no resampling of position).
                view = renderer.render(
                    place.id, pano.x_m, pano.y_m, ref.yaw_deg + true_h, pano_id=pano.id
                )
                image = view.image
            parallax = view.parallax
            path = folder / f"{round(k * STEP_DEG) % 360:03d}.jpg"
            if not cv2.imwrite(str(path), image, [cv2.IMWRITE_JPEG_QUALITY, opts.jpeg_quality]):
                raise DatasetError(f"cannot write {path}")
    finally:
        if visit.changed:
            renderer.set_override(place.id, pano.id, None)
    truth = {
        "place": place.id,
        "visit": visit.name,
        "mode": opts.mode,
        "source_panorama": pano.id,
        "frame": f"reference panorama {ref.id!r} of the place (heading 0 = its middle column)",
        "x_m": round(visit.dx_m, 4),
        "y_m": round(visit.dy_m, 4),
        # absolute world position, so a benchmark can tell which taught viewpoint is nearest
        "world_x_m": round(ref.x_m + visit.dx_m, 4),
        "world_y_m": round(ref.y_m + visit.dy_m, 4),
        "level": place.level,
        "start_heading_deg": visit.plan.start_heading_deg,
        "headings_deg": visit.plan.headings_deg,
        "pitch_deg": visit.plan.pitch_deg,
        "roll_deg": visit.plan.roll_deg,
        "parallax": parallax,
        "env_change": visit.changed,
    }
    (folder / "truth.json").write_text(json.dumps(truth, indent=1) + "\n")
    return len(visit.plan.headings_deg)


def _write_summary(world: World, out: Path, opts: RenderOptions, summary: DatasetSummary) -> None:
    info = {
        "world": world.name,
        "world_dir": str(world.root),
        "mode": opts.mode,
        "seed": opts.seed,
        "width": opts.camera.width,
        "height": opts.camera.height,
        "hfov_deg": opts.camera.hfov_deg,
        "jpeg_quality": opts.jpeg_quality,
        "headings_deg": [int(k * STEP_DEG) for k in range(STEPS)],
        "places": summary.visits,
        "distractors": sorted(p for p, v in summary.visits.items() if len(v) < 2),
        # the places' areas (open-plan spaces of several places), for `offload db import`
        # and the benchmark's area answers
        "areas": {p.id: p.area for p in world.places if p.area and p.id in summary.visits},
        "rotation_only_places": sorted(p.id for p in world.places if p.layout is None),
        "imperfections": opts.imperfections.model_dump() if opts.mode == "thesis" else None,
        "env_change": opts.env_change.model_dump() if opts.mode == "thesis" else None,
    }
    (out / "dataset.json").write_text(json.dumps(info, indent=1) + "\n")
