"""`offload db lookalikes`: which taught places a robot would be told for one another
(vision.lookalikes), with what to do about it."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path
from shlex import quote
from typing import TYPE_CHECKING

from vision.config import SPEC_HELP

if TYPE_CHECKING:
    from vision.lookalikes import Told


def add_parser(dsub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    la = dsub.add_parser(
        "lookalikes",
        help="localise every stored visit against the others: which places a robot would be "
        "told for one another",
    )
    la.add_argument("--db", type=Path, required=True)
    la.add_argument(
        "--config",
        default="default",
        help=SPEC_HELP + " (default: default, read at the field of view a worker would)",
    )
    la.add_argument(
        "--place",
        action="append",
        metavar="PLACE",
        help="check only this place's visits (repeatable; against the whole database)",
    )
    la.add_argument("--json", action="store_true")
    la.set_defaults(func=_lookalikes)


def _lookalikes(args: argparse.Namespace) -> int:
    from rich.progress import Progress

    from vision.camera import worker_config
    from vision.config import preset
    from vision.database import KeypointDB
    from vision.lookalikes import check_visits, lookalikes

    with KeypointDB(args.db, create=False, read_only=True) as db:
        config = worker_config(db, preset(args.config))
        with Progress(transient=True) as progress:
            task = progress.add_task("localising each visit", total=None)
            checks = check_visits(
                db,
                config,
                lambda i, n: progress.update(task, completed=i, total=n),
                places=args.place,
            )
        areas = db.areas()
    pairs = lookalikes(checks, areas)
    if args.json:
        json.dump(
            {
                "db": str(args.db),
                "config": args.config,
                "hfov_deg": config.votes.hfov_deg,
                "visits": [
                    asdict(c) | {"mistaken": c.mistaken, "lookalike": c.lookalike} for c in checks
                ],
                "lookalikes": [asdict(p) for p in pairs],
            },
            sys.stdout,
            indent=1,
        )
        print()
        return 0
    if not checks:
        print(f"{args.db} holds fewer than two places: nothing to tell apart")
        return 0
    print(
        f"each of the {len(checks)} visits of {args.db} localised against the others"
        f" ({args.config}): with its place's other visits, and with its place left out"
    )
    for c in checks:
        parts = [] if c.taught is None else [_told(c.taught)]
        parts.append(f"its place left out, {_told(c.untaught)}")
        alone = " (its place's only visit)" if c.taught is None else ""
        flag = "  <- a mistake" if c.mistaken else ("  <- a look-alike" if c.lookalike else "")
        print(f"  {c.place}/{c.visit}{alone}: {'; '.join(parts)}{flag}")
    taught = [c for c in checks if c.taught is not None]
    own = sum(c.taught.confident == c.place for c in taught)  # type: ignore[union-attr]
    print(
        f"with their place's other visits, {own} of {len(taught)} were told their own place and"
        f" {sum(c.mistaken for c in checks)} another; with their place left out,"
        f" {sum(c.lookalike is not None for c in checks)} of {len(checks)} were told another"
    )
    if not pairs:
        print("no look-alikes: no visit was told another place with confidence")
        return 0
    print("look-alikes:")
    for p in pairs:
        a, b = p.places
        said = []
        if p.visits:
            said.append(f"its place left out, {', '.join(p.visits)} told the other")
        if p.mistaken:
            said.append(f"even with its place taught, {', '.join(p.mistaken)}")
        print(f"  {a} ~ {b}: {'; '.join(said)}")
        # quoted, so it pastes as it reads whatever the names hold (spaces, quotes)
        area = f"`offload db area {quote(a)} {quote(b)} --area NAME --db {quote(str(args.db))}`"
        if p.same_area:
            print(
                f"    one area already ({areas[a]}): the robot is sure of the area, not the place"
            )
        elif p.mistaken:
            # told the other place though its own was taught: the likelier cause is a visit
            # taught with the robot in the other room, so that is asked first
            them = "it" if len(p.mistaken) == 1 else "them"
            remove = " ".join(quote(v) for v in p.mistaken)
            print(f"    the robot would be told the wrong one there. {_asks(p.mistaken, p.places)}")
            print(
                f"    If not, `offload db remove {remove} --db {quote(str(args.db))}` takes"
                f" {them} out (teach {them} again in the room named); if so and they are one"
                f" open space, {area}; otherwise teach each a visit from where the robot will"
                " be put down"
            )
        else:
            seen = " or ".join(sorted({v.split("/")[0] for v in p.visits}))
            print(
                f"    a robot put down in {seen} away from where it was taught may be told the"
                f" other: teach it from more spots, or {area} if they are one open space"
            )
    return 0


def _asks(visits: tuple[str, ...], places: tuple[str, str]) -> str:
    """Whether the robot was where each of `visits` (told the other of `places`) says."""
    asks = []
    for v in visits:
        own = v.split("/")[0]
        other = places[1] if own == places[0] else places[0]
        asks.append(f"Was the robot in {own} when {v} was taught? It looks like {other}.")
    return " ".join(asks)


def _told(t: Told) -> str:
    if t.confident is not None:
        return f"told {t.confident} after {t.frame} frames"
    best = "" if t.answer is None else f" (best {t.answer}, ratio {_ratio(t.ratio)})"
    return f"unknown{best}"


def _ratio(r: float | None) -> str:
    return "-" if r is None else f"{r:.2f}"
