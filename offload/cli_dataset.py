"""`offload dataset render` and `offload world import-zind|generate|check`: sim worlds and
the sweep datasets rendered from them (heavy imports happen inside the handlers)."""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from offload.cli_paths import check_writable
from robotd.errors import ConfigError

if TYPE_CHECKING:
    from rich.console import Console
    from rich.progress import Progress

    from hal.world.imperfect import Imperfections


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the `dataset` and `world` command groups to `sub`."""
    ds = sub.add_parser("dataset", help="render sweep datasets from a world")
    ds_sub = ds.add_subparsers(dest="dataset_command", required=True, metavar="COMMAND")
    r = ds_sub.add_parser(
        "render",
        help="render DATASET/<place>/<visit>/<heading>.jpg from a world",
        description="Mode real: every panorama a visit (36 headings, rotation only). Mode "
        "thesis: visits A-D within 0.3 m of each place's reference panorama with robot "
        "imperfections and parallax, plus a later visit E with environment change.",
    )
    r.add_argument("--world", required=True, help="world folder, or 'demo' for the embedded one")
    r.add_argument("--out", required=True, type=Path, help="dataset folder to write")
    r.add_argument("--size", default="640x480", help="frame size WxH (default 640x480)")
    r.add_argument("--hfov", type=float, default=48.8, help="horizontal field of view, degrees")
    r.add_argument("--mode", choices=("real", "thesis"), default="real")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--jpeg-quality", type=int, default=90, metavar="Q")
    r.add_argument("--perfect", action="store_true", help="thesis mode without robot imperfections")
    r.add_argument(
        "--exposure-ev",
        type=float,
        default=0.0,
        metavar="EV",
        help="thesis mode: every frame's exposure offset in stops, before the clip "
        "(-2: a quarter of the light, +2: bright enough to clip; default 0)",
    )
    r.add_argument("--json", action="store_true", help="print the summary as JSON")
    r.set_defaults(func=_render)

    w = sub.add_parser("world", help="make and check sim worlds")
    w_sub = w.add_subparsers(dest="world_command", required=True, metavar="COMMAND")
    z = w_sub.add_parser("import-zind", help="turn a ZInD tour (zind_data.json) into a world")
    z.add_argument("zind_dir", type=Path)
    z.add_argument("--out", required=True, type=Path, help="world folder to write (world.json)")
    z.set_defaults(func=_import_zind)
    g = w_sub.add_parser("generate", help="generate N box-room places from the demo images")
    g.add_argument("--places", required=True, type=int)
    g.add_argument("--out", required=True, type=Path)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--visits", type=int, default=2, help="panoramas per place (default 2)")
    g.add_argument("--pano-width", type=int, default=1024, help="panorama width, px (default 1024)")
    g.set_defaults(func=_generate)
    c = w_sub.add_parser(
        "check", help="validate a world (its panoramas decoded too) and print its places"
    )
    c.add_argument("world")
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=_check)


def parse_size(text: str) -> tuple[int, int]:
    """'640x480' -> (640, 480). Raises ConfigError naming --size."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m or int(m.group(1)) < 8 or int(m.group(2)) < 8:
        raise ConfigError(f"--size must be WIDTHxHEIGHT (e.g. 640x480, each >= 8), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _check_seed(seed: int) -> None:
    if seed < 0:  # numpy's generators take none below 0
        raise ConfigError(f"--seed must be >= 0, got {seed}")


def _progress(label: str) -> Progress:
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn(f"[bold]{label}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.description}"),
        transient=False,
        console=_console(),
    )


def _console() -> Console:
    from rich.console import Console

    return Console(stderr=True)


def _imperfections(args: argparse.Namespace) -> Imperfections:
    """The robot's imperfections (none with --perfect), shifted by --exposure-ev. Raises
    ConfigError for an offset real mode cannot apply or one out of range."""
    from pydantic import ValidationError

    from hal.world.imperfect import Imperfections

    ev = args.exposure_ev
    if ev and args.mode != "thesis":
        # real mode writes each panorama's own views, with no camera in between
        raise ConfigError(f"--exposure-ev needs --mode thesis, got --mode {args.mode}")
    base = Imperfections.none() if args.perfect else Imperfections()
    try:
        return Imperfections.model_validate({**base.model_dump(), "exposure_ev": ev})
    except ValidationError:
        raise ConfigError(f"--exposure-ev must be a number from -10 to 10, got {ev}") from None


def _render(args: argparse.Namespace) -> int:
    from hal.world.dataset_render import RenderOptions, check_new_out, plan_size, render_dataset
    from hal.world.manifest import load_world
    from hal.world.render import CameraModel

    width, height = parse_size(args.size)
    _check_seed(args.seed)
    if not 0 <= args.jpeg_quality <= 100:
        raise ConfigError(f"--jpeg-quality must be 0-100, got {args.jpeg_quality}")
    try:
        camera = CameraModel(width, height, args.hfov)
    except ValueError as err:
        raise ConfigError(f"--hfov/--size: {err}") from err
    imperfections = _imperfections(args)
    check_new_out(args.out)  # before the world is loaded and the progress bar drawn
    check_writable("--out", args.out, args.out.parent)
    world = load_world(args.world)
    opts = RenderOptions(
        mode=args.mode,
        camera=camera,
        seed=args.seed,
        jpeg_quality=args.jpeg_quality,
        imperfections=imperfections,
    )
    total = plan_size(world, args.mode)
    with _progress(f"rendering {world.name} ({args.mode})") as bar:
        task = bar.add_task("", total=total)
        summary = render_dataset(
            world, args.out, opts, lambda what, n: bar.update(task, advance=n, description=what)
        )
    info = {
        "out": str(summary.out),
        "places": len(summary.visits),
        "visits": sum(len(v) for v in summary.visits.values()),
        "frames": summary.frames,
    }
    if args.json:
        print(json.dumps(info))
    else:
        print(
            f"wrote {info['frames']} frames: {info['places']} places, "
            f"{info['visits']} visits -> {info['out']}"
        )
    return 0


def _import_zind(args: argparse.Namespace) -> int:
    from hal.world.manifest import load_world
    from hal.world.zind import import_zind

    check_writable("--out", args.out, args.out)
    path = import_zind(args.zind_dir, args.out)
    world = load_world(args.out)
    multi = sum(1 for p in world.places if len(p.panoramas) > 1)
    print(f"wrote {path}: {len(world.places)} places ({multi} with 2+ panoramas)")
    return 0


def _generate(args: argparse.Namespace) -> int:
    from hal.world.dataset_render import check_new_out
    from hal.world.generate import generate_world

    if args.places < 1 or args.visits < 1 or args.visits > 26:
        raise ConfigError("--places must be >= 1 and --visits 1-26")
    if args.pano_width < 64 or args.pano_width % 2:
        raise ConfigError(f"--pano-width must be even and >= 64, got {args.pano_width}")
    _check_seed(args.seed)
    check_new_out(args.out, "generate")  # before the progress bar is drawn
    check_writable("--out", args.out, args.out.parent)
    total = args.places * args.visits
    with _progress(f"generating {args.places} places") as bar:
        task = bar.add_task("", total=total)
        path = generate_world(
            args.out,
            args.places,
            args.seed,
            visits=args.visits,
            pano_width=args.pano_width,
            progress=lambda what: bar.update(task, advance=1, description=what),
        )
    print(f"wrote {path}")
    return 0


def _check(args: argparse.Namespace) -> int:
    from hal.world.manifest import load_world
    from hal.world.render import check_panoramas

    world = load_world(args.world)
    check_panoramas(world)
    rows = [
        {
            "place": p.id,
            "label": p.label,
            "panoramas": [q.id for q in p.panoramas],
            "layout": p.layout is not None,
        }
        for p in world.places
    ]
    if args.json:
        print(json.dumps({"world": world.name, "root": str(world.root), "places": rows}))
        return 0
    from rich.table import Table

    table = Table(title=f"world {world.name} ({world.root})")
    for col in ("place", "label", "panoramas", "layout"):
        table.add_column(col)
    for p in world.places:
        table.add_row(
            p.id, p.label, ", ".join(q.id for q in p.panoramas), "yes" if p.layout else "no"
        )
    from rich.console import Console

    Console(file=sys.stdout).print(table)
    return 0
