"""`offload db import|export|backup|stats|prune|reextract|area|camera|lookalikes|remove`: manage a
keypoint database file."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from offload.cli_camera import add_parser as add_camera_parser
from offload.cli_lookalikes import add_parser as add_lookalikes_parser
from offload.cli_paths import check_writable
from offload.cli_serve import positive
from robotd.words import counted, listed
from vision.config import SPEC_HELP
from vision.dataset import MAX_PIXELS
from vision.schema import SCHEMA_VERSION, upgraded

if TYPE_CHECKING:
    from vision.config import VisionConfig
    from vision.database import DbStats, KeypointDB
    from vision.hnsw_file import GraphFile
    from vision.visits import PreparedVisit


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    db = sub.add_parser("db", help="manage a keypoint database")
    dsub = db.add_subparsers(dest="db_command", required=True, metavar="DB_COMMAND")

    imp = dsub.add_parser(
        "import", help="import a dataset folder DATASET/<place>/<visit>/<heading>.jpg"
    )
    imp.add_argument("dataset", type=Path)
    imp.add_argument("--db", type=Path, required=True, help="database file (created if absent)")
    imp.add_argument("--config", default="default", help=SPEC_HELP + " (default: default)")
    imp.add_argument("--replace", action="store_true", help="replace visits already stored")
    imp.add_argument(
        "--move-areas",
        action="store_true",
        help="let the dataset's dataset.json areas move places already stored to another area"
        " (without it such an import is refused before anything is written)",
    )
    imp.add_argument(
        "--max-pixels",
        type=positive(int),
        default=MAX_PIXELS,
        help="largest frame, width x height, as offload serve's (default: 1920x1080 = "
        f"{MAX_PIXELS}): a larger one is refused before anything is extracted",
    )
    imp.set_defaults(func=_import)

    ex = dsub.add_parser(
        "export",
        help="write the stored sweeps as a dataset folder (for offload bench on a lab's own "
        "places)",
    )
    ex.add_argument("--db", type=Path, required=True)
    ex.add_argument("--out", type=Path, required=True, help="a new folder")
    ex.add_argument(
        "--config",
        default="default",
        help=SPEC_HELP + " (its votes.hfov_deg, or the one the sweeps agree on, goes into "
        "dataset.json, as a worker would read them)",
    )
    ex.add_argument(
        "--skip-part-turns",
        action="store_true",
        help="leave out (and name) the visits that are not a frame every 10 deg all the way "
        "round (a --frames 18 learn), where the export refuses them otherwise",
    )
    ex.set_defaults(func=_export)

    bk = dsub.add_parser(
        "backup",
        help="copy the database into a new file while workers serve it (every learn "
        "committed when it begins; a cp of the file can miss the latest, in its -wal), as "
        "it is: an older schema is kept, for the program before an upgrade",
    )
    bk.add_argument("--db", type=Path, required=True)
    bk.add_argument("--out", type=Path, required=True, help="a new file")
    bk.set_defaults(func=_backup)

    st = dsub.add_parser(
        "stats",
        help="places, visits, sets, keypoints, bytes, and the search graph file DB-hnsw: "
        "whether the next `offload serve` reads, extends or rebuilds it",
    )
    st.add_argument("--db", type=Path, required=True)
    st.add_argument(
        "--config",
        default="default",
        help=SPEC_HELP + "; the one `offload serve` is given (default: default): its "
        "votes.hnsw_m and score.use_pruned decide whether the graph file fits",
    )
    st.add_argument("--json", action="store_true")
    st.set_defaults(func=_stats)

    pr = dsub.add_parser(
        "prune",
        help="recompute the pruning flags (thesis section 3.3); stopped midway, run it again"
        " with the same --config: it resumes",
    )
    pr.add_argument("--db", type=Path, required=True)
    pr.add_argument("--config", default="default", help=SPEC_HELP)
    pr.add_argument("--json", action="store_true")
    pr.set_defaults(func=_prune)

    rx = dsub.add_parser(
        "reextract",
        help="re-extract every set from its stored frame; stopped midway, run it again with"
        " the same --config: it resumes",
    )
    rx.add_argument("--db", type=Path, required=True)
    rx.add_argument("--config", default="default", help=SPEC_HELP)
    rx.add_argument("--json", action="store_true")
    rx.set_defaults(func=_reextract)

    ar = dsub.add_parser(
        "area",
        help="put places in an area (one open-plan space): decisions then also say how "
        "sure they are of the area",
    )
    ar.add_argument("places", nargs="+", help="places already taught")
    ar.add_argument("--db", type=Path, required=True)
    which = ar.add_mutually_exclusive_group(required=True)
    which.add_argument("--area", help="the area's name")
    which.add_argument("--none", action="store_true", help="take the places out of their area")
    ar.set_defaults(func=_area)

    add_camera_parser(dsub)

    rm = dsub.add_parser(
        "remove",
        help="remove visits (place/visit) or whole places, in one transaction (a learn gone "
        "wrong, a room that is no more)",
    )
    rm.add_argument("names", nargs="+", help="places, or visits as place/visit")
    rm.add_argument("--db", type=Path, required=True)
    rm.set_defaults(func=_remove)

    add_lookalikes_parser(dsub)


def writing(path: Path, create: bool = True) -> KeypointDB:
    """The database a command writes, opened (and migrated: a write needs this program's
    schema); a file it upgraded is said on stderr, once, with the copy kept of it as it
    was, since the older program a lab may roll back to cannot open it then."""
    from vision.database import KeypointDB

    db = KeypointDB(path, create=create)
    if db.migrated is not None:
        print(f"offload: {upgraded(path, *db.migrated, found=db.kept_found)}", file=sys.stderr)
    return db


def _import(args: argparse.Namespace) -> int:
    from contextlib import ExitStack

    from vision.config import preset
    from vision.dataset import dataset_areas, frame_sizes, mixed_sizes, scan
    from vision.db_file import check_path
    from vision.visits import prepare_visit

    cfg = preset(args.config)
    with ExitStack() as stack:
        # The database is checked before minutes of extraction: a file that is no keypoint
        # database, locked, read-only, of another extraction or holding these visits is
        # refused now. A new file is only created once the visits are ready (a failed
        # import leaves none behind).
        check_path(args.db)
        db = stack.enter_context(writing(args.db)) if args.db.exists() else None
        visits = scan(args.dataset, int(cfg.score.step_deg))  # refuses a bad folder up front
        areas = dataset_areas(args.dataset, visits)
        if db is not None:
            pairs = [(v.place, v.visit) for v in visits]
            db.check_import(cfg, pairs, args.replace)
            _say_shared(db, pairs)
            db.check_area_moves(areas, args.move_areas)  # its places said first: which rooms
        # every frame's header, a few bytes each: too large, or cut short, before extraction
        sizes = frame_sizes(visits, args.max_pixels, "--max-pixels N")
        mixed = mixed_sizes(sizes)
        if mixed is not None:
            print(f"offload db import: {mixed}", file=sys.stderr)
        prepared = []
        with _visits_done(len(visits)) as done:
            for v in visits:
                names = [str(p) for _, p in v.frames]
                prepared.append(prepare_visit(v.place, v.visit, v.load(), cfg, names))
                done(f"{v.place}/{v.visit}")
        if db is None:
            db = stack.enter_context(writing(args.db))
        infos = db.write_visits(
            prepared, cfg, replace=args.replace, areas=areas, move_areas=args.move_areas
        )
    kp = sum(i.keypoints for i in infos)
    kept = sum(i.keypoints_pruned for i in infos)
    print(
        f"imported {counted(len(infos), 'visit')} of "
        f"{counted(len({i.place for i in infos}), 'place')} into "
        f"{args.db}: {kp} keypoints, {kept} after pruning"
    )
    _say_exposure(prepared)
    return 0


def _say_exposure(prepared: list[PreparedVisit]) -> None:
    """A line on stderr for each visit imported too dark, clipped or bare to localise from
    (vision.exposure): imported all the same, since a lab may want it, but said, where a
    black sweep imports without an error otherwise."""
    from vision.exposure import visit_exposure

    for v in prepared:
        got = visit_exposure(v.frames, [len(f) for f in v.features])
        said = None if got is None else got.said(f"{v.place}/{v.visit}")
        if said:
            print(f"offload db import: warning: {said}", file=sys.stderr, flush=True)


def _say_shared(db: KeypointDB, visits: list[tuple[str, str]]) -> None:
    """Say on stderr, before anything is written, the places already stored that the
    import's `visits` (place, visit) add visits to: another lab's of that name may be
    another room."""
    shared = db.shared_places(visits)
    if shared:
        said = listed(
            [f"{p} ({', '.join(n)} beside {', '.join(o)})" for p, (n, o) in shared.items()], 5
        )
        print(
            f"offload db import: adds visits to places already stored in {db.path}: {said}:"
            " the same rooms? (if another lab's is another room, stop now and rename its"
            " folder in the dataset)",
            file=sys.stderr,
            flush=True,
        )


@contextmanager
def _visits_done(total: int) -> Iterator[Callable[[str], None]]:
    """A callable to tell as each of `total` visits is extracted: a bar on a terminal's
    stderr; elsewhere (a log, a pipe, a job runner) a line on stderr per visit, since a bar
    there showed nothing but an empty line for the minutes an import takes."""
    import time

    if sys.stderr.isatty():
        from rich.console import Console
        from rich.progress import Progress

        with Progress(console=Console(stderr=True), transient=True) as progress:
            task = progress.add_task("extracting", total=total)
            yield lambda _: progress.advance(task)
        return
    t0 = time.monotonic()
    count = 0

    def line(name: str) -> None:
        nonlocal count
        count += 1
        print(
            f"offload db import: extracted {name} ({count}/{total}, {time.monotonic() - t0:.0f} s)",
            file=sys.stderr,
            flush=True,
        )

    yield line


def _export(args: argparse.Namespace) -> int:
    from robotd.errors import DatabaseError
    from vision.camera import worker_config
    from vision.config import preset
    from vision.database import KeypointDB
    from vision.dataset import write_dataset

    check_writable("--out", args.out, args.out.parent)
    with KeypointDB(args.db, create=False, read_only=True) as db:
        # Reads miss damage in pages they do not touch (the visits are read from an index
        # alone): an export of a damaged file is refused, not written with rows missing.
        db.check_intact()
        hfov = worker_config(db, preset(args.config)).votes.hfov_deg
        visits = db.visit_headings()
        if not visits:
            raise DatabaseError(f"{args.db} holds no visits to export: teach or import some first")
        if args.skip_part_turns:
            visits = _whole_turns(args.db, visits)
        info = {
            "source": f"offload db export of {args.db}",
            "hfov_deg": hfov,
            "areas": db.areas(),
            "visits": len(visits),
            # a robot's frames are named by their nominal heading; its odometry's stays
            # in the database (the default model measures the turns from the frames)
            "headings": "nominal",
        }
        write_dataset(args.out, visits, db.visit_frames, info)
    places = counted(len({p for p, _, _ in visits}), "place")
    print(f"{args.out}: {counted(len(visits), 'visit')} of {places}, field of view {hfov:g} deg")
    return 0


def _backup(args: argparse.Namespace) -> int:
    from robotd.errors import DatabaseError
    from vision.database import KeypointDB

    if args.out.exists():  # before the integrity check's read of the whole file
        raise DatabaseError(f"{args.out}: already exists (back up into a new file)")
    if not args.out.parent.is_dir():
        raise DatabaseError(f"{args.out}: no folder {args.out.parent} to back up into")
    check_writable("--out", args.out, args.out.parent)
    # read only: the copy a lab takes before an upgrade must be the file as it was, which
    # the program it may roll back to can open
    with KeypointDB(args.db, create=False, read_only=True) as db:
        db.backup(args.out)
    with KeypointDB(args.out, create=False, read_only=True) as copy:
        got = copy.stats()
        version = copy.schema_version()
    kept = "" if version == SCHEMA_VERSION else f", schema version {version} as the file was"
    print(
        f"{args.out}: {counted(got.visits, 'visit')} of {counted(got.places, 'place')}, "
        f"{args.out.stat().st_size / 1e6:.1f} MB{kept} (a worker on it builds its search "
        "graph at its first start)"
    )
    return 0


def _whole_turns(
    db: Path, visits: list[tuple[str, str, list[float]]]
) -> list[tuple[str, str, list[float]]]:
    """The visits that are whole turns (`--skip-part-turns`), the others named on stderr."""
    from robotd.errors import DatabaseError
    from vision.dataset import nominal_headings

    whole, part = [], []
    for p, v, hs in visits:
        if nominal_headings(hs) is None:
            part.append(f"{p}/{v}")
        else:
            whole.append((p, v, hs))
    if part:
        said = f"{counted(len(part), 'part turn')}: {', '.join(part)}"
        print(f"offload db export: left out {said}", file=sys.stderr)
    if not whole:
        raise DatabaseError(f"{db} holds no whole turn to export, only part turns")
    return whole


def _remove(args: argparse.Namespace) -> int:
    from robotd.errors import DatabaseError
    from vision.db_file import is_damaged

    with writing(args.db, create=False) as db:
        gone = db.remove(args.names)
        left = db.stats()
        print(
            f"removed {counted(len(gone), 'visit')} from {args.db}: "
            f"{', '.join(f'{p}/{v}' for p, v in gone)}; {counted(left.visits, 'visit')} of "
            f"{counted(left.places, 'place')} left (workers reload at their next sweep)"
        )
        # the removal is committed: a file that cannot be compacted now only stays as large
        try:
            before, after = db.compact()
        except DatabaseError as err:
            if is_damaged(err):  # met reading the whole file: it needs restoring, not compacting
                raise
            print(f"{err}; the removal stands")
        else:
            print(f"{args.db}: {before / 1e6:.1f} -> {after / 1e6:.1f} MB on disk")
    return 0


def _area(args: argparse.Namespace) -> int:

    with writing(args.db, create=False) as db:
        before = db.areas()
        areas = db.set_area(None if args.none else args.area, args.places)
    if args.none:
        # nothing to take out: said, where the lab may have meant another place or database
        for place in sorted(set(args.places)):
            if place not in before:
                print(f"{place} was in no area")
    for area in sorted(set(areas.values())):
        print(f"{area}: {', '.join(sorted(p for p, a in areas.items() if a == area))}")
    if not areas:
        print("no areas")
    return 0


def _print_stats(
    stats: DbStats, as_json: bool, graph: GraphFile, config: str, more: dict[str, Any] | None = None
) -> None:
    """`stats`, and the search graph file as a start configured `config` sees it (after a
    prune or re-extraction: rebuilt); `more` keys are added to the JSON."""
    if as_json:
        got = stats.model_dump() | {"graph_file": graph.model_dump()} | (more or {})
        json.dump(got, sys.stdout, indent=2)
        print()
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(show_header=False)
    for key in ("places", "visits", "sets", "keypoints", "keypoints_pruned", "bytes"):
        t.add_row(
            key.replace("_pruned", " after pruning").replace("_", " "), f"{getattr(stats, key):,}"
        )
    ratio = stats.keypoints / stats.keypoints_pruned if stats.keypoints_pruned else None
    t.add_row("pruning ratio", "-" if ratio is None else f"{ratio:.2f}x")
    t.add_row("visits with stored headings", f"{stats.visits_measured:,} of {stats.visits:,}")
    for area in sorted(set(stats.areas.values())):
        t.add_row(f"area {area}", ", ".join(sorted(p for p, a in stats.areas.items() if a == area)))
    # the names `offload db remove` takes (a place, or place/visit)
    for place, visits in stats.place_visits.items():
        t.add_row(f"place {place}", ", ".join(visits))
    Console().print(t)
    # lines of their own, not wrapped in a table's cell
    print(f"search graph file: {_graph_file(graph)}")
    print(
        f"next start (offload serve --config {config}): {graph.next_start}, "
        f"{_NEXT[graph.next_start]} ({graph.why})"
    )


# what the next start does with the graph file, by its `search_graph` log event's word
_NEXT = {
    "loaded": "reads the graph from the file",
    "extended": "reads the graph from the file, adds the visits learned since, writes it again",
    "built": "builds the graph and writes the file",
    "rebuilt": "builds the graph anew and replaces the file",
    "unused": "neither reads nor writes the file",
}


def _graph_file(graph: GraphFile) -> str:
    if graph.bytes is None:
        return f"none at {graph.path}"
    got = f"{graph.path}, {graph.bytes / 1e6:.1f} MB"
    if graph.graph_degree is not None:
        got += f", graph degree {graph.graph_degree}, {graph.visits} visits, {graph.rows:,} rows"
    return got


def _stats(args: argparse.Namespace) -> int:
    from vision.config import preset
    from vision.database import KeypointDB
    from vision.exposure import stored_exposures

    with KeypointDB(args.db, create=False, read_only=True) as db:
        graph = _graph(db, preset(args.config))
        exposures = stored_exposures(db)
        version = db.schema_version()  # the file's own: read only, never migrated here
        if args.json:
            got = {f"{p}/{v}": e.as_dict() for (p, v), e in exposures.items()}
            more = {"exposure": got, "schema_version": version}
            _print_stats(db.stats(), True, graph, args.config, more)
            return 0
        _print_stats(db.stats(), False, graph, args.config)
    print(f"keypoint database: {schema_said(version)}")
    # per visit, too dark, clipped or bare to localise from (vision.exposure)
    for (p, v), e in exposures.items():
        said = e.said(f"{p}/{v}")
        if said:
            print(f"warning: {said}")
    return 0


def schema_said(version: int) -> str:
    """A file's schema `version` as `offload db stats` says it: where it is older than this
    program's, what the next command that writes does to it, which a lab rolling back must
    know before it runs one."""
    if version >= SCHEMA_VERSION:
        return f"schema {version}"
    return (
        f"schema {version} (this offload writes {SCHEMA_VERSION}: the next command that writes"
        f" migrates it, after which an offload of schema {version} cannot open it)"
    )


def _graph(db: KeypointDB, cfg: VisionConfig) -> GraphFile:
    """The search graph file beside `db` as a start configured `cfg` sees it."""
    from vision.hnsw_file import graph_path, next_start

    rows = db.visit_keypoints(pruned=cfg.score.use_pruned)
    return next_start(graph_path(db.path), rows, cfg.votes)


def _prune(args: argparse.Namespace) -> int:
    from vision.config import preset

    cfg = preset(args.config)
    with writing(args.db, create=False) as db:
        stats = db.prune(cfg.match.threshold, cfg.score.step_deg, say=_said("prune"))
        _print_stats(stats, args.json, _graph(db, cfg), args.config)
    return 0


def _reextract(args: argparse.Namespace) -> int:
    from vision.config import preset

    cfg = preset(args.config)
    with writing(args.db, create=False) as db:
        stats = db.reextract(cfg, say=_said("reextract"))
        _print_stats(stats, args.json, _graph(db, cfg), args.config)
    return 0


def _said(command: str) -> Callable[[str], None]:
    """A line on stderr for a visit a whole-file command met changed by a learn."""
    return lambda what: print(f"offload db {command}: {what}", file=sys.stderr, flush=True)
