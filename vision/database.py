"""The keypoint database: one SQLite file (WAL), schema versioned with migrations.

places -> visits (one stored sweep each) -> sets (place, visit, heading) holding the
keypoints (float32 N x 6: x, y, size, angle, response, octave), their uint8 descriptors,
the pruning flag per keypoint, and the source frame (JPEG/PNG bytes) so that features can
be re-extracted with other settings. Every write is one transaction: a visit is stored
whole or not at all.
"""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Callable, Iterable, Sequence
from functools import partial
from itertools import groupby
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING

import numpy as np
from pydantic import BaseModel

from robotd.errors import DatabaseError
from robotd.words import listed
from vision.config import PRESETS, ExtractConfig, VisionConfig, preset
from vision.dataset import frame_encoding
from vision.db_file import (
    BUSY_TIMEOUT_S,
    Transaction,
    backup,
    check_kind,
    check_path,
    connect,
    damaged_error,
    full_error,
    is_busy,
    is_full,
    locked_error,
    one_line,
    use_wal,
    wal_path,
    writable,
)
from vision.extract import decode, extract
from vision.hnsw_file import graph_path
from vision.names import AREA_RULE, is_area_name
from vision.prune import keep_masks
from vision.schema import MIGRATIONS, SCHEMA_VERSION, newer, read_as_current
from vision.visits import (
    MeasuredHeadings,
    PreparedVisit,
    SetRecord,
    held,
    measure_headings,
    prepare_visit,
    visit_records,
)

if TYPE_CHECKING:  # vision.camera measures SetRecords
    from vision.camera import FovEstimate


def extract_mismatch(path: Path, stored: ExtractConfig, config: VisionConfig) -> str:
    """Why `path`, extracted with `stored`, cannot take or serve `config`: the settings
    that differ, and a configuration that extracts as the file was (a preset, if one does),
    for every command that refuses such a file to say alike."""
    keys = [
        k for k in ExtractConfig.model_fields if getattr(stored, k) != getattr(config.extract, k)
    ]
    diff = ", ".join(
        f"extract.{k} is {getattr(stored, k)!r} there, {getattr(config.extract, k)!r} in "
        f"{config.name}"
        for k in keys
    )
    same = [name for name in PRESETS if preset(name).extract == stored]
    spec = (
        same[0]
        if same
        else config.name + "".join(f"+extract.{k}={getattr(stored, k)}" for k in keys)
    )
    which = (
        "no preset extracts"
        if not same
        else f"presets {' and '.join(same)} extract"
        if len(same) > 1
        else f"preset {same[0]} extracts"
    )
    return (
        f"{path} was extracted with other settings than configuration {config.name!r}: {diff};"
        f" {which} as the file was: use --config {spec}, or re-extract the file with "
        f"`offload db reextract --db {path} --config {config.name}`, or use another file"
    )


class DbStats(BaseModel):
    places: int
    visits: int
    sets: int
    keypoints: int
    keypoints_pruned: int
    bytes: int
    # visits whose headings this program measured when they were written (the rest are
    # measured at every load: `offload db reextract` stores them)
    visits_measured: int = 0
    # place -> area, for the places that belong to one
    areas: dict[str, str] = {}
    # place -> its visits' names (what `offload db remove` takes)
    place_visits: dict[str, list[str]] = {}
    extract_config: dict[str, object] | None = None


class VisitInfo(BaseModel):
    place: str
    visit: str
    sets: int
    keypoints: int
    keypoints_pruned: int
    # the camera's field of view measured from the sweep (vision.camera), and the one the
    # configuration assumes: a lab's camera is told to the worker by `votes.hfov_deg`
    camera_hfov_deg: float | None = None
    camera_hfov_closed: bool | None = None
    assumed_hfov_deg: float | None = None
    camera_differs: bool = False  # by more than a sweep's measurement can be off


class KeypointDB:
    """The keypoint database in one SQLite file. A context manager.

    Opened read-only where the file or its folder cannot be written (a read-only mount),
    or where asked (`read_only`: the commands that only read): the reading commands work,
    a file of an older schema is read without being migrated, a write is refused naming
    the file. Every error is a DatabaseError naming the file and what is wrong (another
    process's lock a DatabaseBusyError); damage SQLite finds in the file, at whichever
    statement or row, is `vision.db_file.damaged_error` (what SQLite said, and to restore
    the file or move it aside). Damage in pages a command does not read goes unseen
    unless it calls `check_intact`."""

    def __init__(self, path: str | Path, *, create: bool = True, read_only: bool = False) -> None:
        """Open (or, with `create`, make) the file and migrate it to this program's schema,
        `migrated` then saying from which version to which. With `read_only` (a command
        that only reads) it is never written: a file of an older schema is read as it is
        (vision.schema.read_as_current), so the older program can still open it."""
        self.path = Path(path)
        check_path(self.path, create)
        mounted_ro = not writable(self.path)  # a read-only mount, file or folder
        self.read_only = read_only or mounted_ro
        self._asked_read_only = read_only
        self.migrated: tuple[int, int] | None = None
        try:
            self._conn = connect(self.path, mounted_ro)
        except sqlite3.Error as err:
            raise DatabaseError(f"{self.path}: cannot open it: {err}") from err
        try:
            # before anything is written into a foreign file
            fresh = check_kind(self._conn, self.path, mounted_ro)
            version = self._conn.execute("PRAGMA user_version").fetchone()[0]
            if version > SCHEMA_VERSION:
                raise DatabaseError(newer(self.path, version))
            if self.read_only:
                self._read_as_is(fresh, version, chosen=not mounted_ro)
            else:
                use_wal(self._conn, self.path)
            self._conn.execute("PRAGMA foreign_keys=ON")
            if not self.read_only:
                self._migrate()
        except sqlite3.DatabaseError as err:
            self.close()
            if is_busy(err):  # a lock another process holds, met reading: it may end
                raise locked_error(self.path) from err
            if is_full(err):  # its -shm not grown, a migration not written: a full disk
                raise full_error(self.path) from err
            raise DatabaseError(f"{self.path}: not a usable keypoint database: {err}") from err
        except BaseException:
            self.close()
            raise

    def _read_as_is(self, fresh: bool, version: int, chosen: bool) -> None:
        """Read the file as it is: older schemas through views, never migrated; where
        reading only was `chosen` (not forced by a read-only mount) SQLite refuses writes."""
        if fresh:
            where = "" if chosen else " and read-only here"
            raise DatabaseError(f"{self.path} is empty{where}: nothing to read")
        if version < SCHEMA_VERSION:
            read_as_current(self._conn, version)
        if chosen:
            # SQLite itself then refuses any write (the views above are made before it)
            self._conn.execute("PRAGMA query_only = ON")

    # --- schema ---------------------------------------------------------------------
    def _migrate(self) -> None:
        # 0: a new file, made rather than upgraded (nothing older held it): nothing to say
        first = version = self._conn.execute("PRAGMA user_version").fetchone()[0]
        while version < SCHEMA_VERSION:
            with self._tx():
                # read again under the write lock: another process opening the file at the
                # same moment (two workers started together on a new database) may have
                # migrated it since, and the same migration again would fail on its tables
                version = self._conn.execute("PRAGMA user_version").fetchone()[0]
                if version >= SCHEMA_VERSION:
                    break
                for stmt in MIGRATIONS[version].split(";"):
                    if stmt.strip():
                        self._conn.execute(stmt)
                self._conn.execute(f"PRAGMA user_version = {version + 1}")
            if first > 0:
                start = version if self.migrated is None else self.migrated[0]
                self.migrated = (start, version + 1)
            version += 1

    def check_writable(self) -> bool:
        """Whether the file can be written here now (two access() calls). One opened
        read-only because it could not be (a read-only mount or folder; not `read_only`
        asked for) that now can is opened again read-write in place, on the calling thread:
        a worker whose folder was made writable stores its next learn without a restart.
        Raises as the constructor."""
        if self.read_only and not self._asked_read_only and writable(self.path):
            again = KeypointDB(self.path, create=False)
            self.close()
            self._conn, self.read_only, self.migrated = again._conn, False, again.migrated
        return not self.read_only and writable(self.path)

    def _tx(self, wait_s: float = BUSY_TIMEOUT_S) -> Transaction:
        if self.read_only and writable(self.path):
            raise DatabaseError(f"{self.path} is opened for reading only: nothing was changed")
        if self.read_only:
            raise DatabaseError(
                f"{self.path} is read-only here (its folder or the file cannot be written):"
                " nothing was changed"
            )
        return Transaction(self._conn, self.path, wait_s)

    # --- writing --------------------------------------------------------------------
    def add_visit(
        self,
        place: str,
        visit: str,
        frames: Sequence[tuple[float, bytes]],
        config: VisionConfig | None = None,
        replace: bool = False,
    ) -> VisitInfo:
        """Extract, prune and store one sweep in one transaction (default configuration
        unless `config` is given)."""
        cfg = config or preset("default")
        return self.write_visits([prepare_visit(place, visit, frames, cfg)], cfg, replace)[0]

    def write_visits(
        self,
        visits: Iterable[PreparedVisit],
        config: VisionConfig,
        replace: bool = False,
        areas: dict[str, str] | None = None,
        wait_s: float = BUSY_TIMEOUT_S,
    ) -> list[VisitInfo]:
        """Store prepared visits and the `areas` (place -> area) of their places, all in
        one transaction (all or nothing), waiting up to `wait_s` for another process's
        write lock (DatabaseError after)."""
        infos = []
        with self._tx(wait_s):
            self._check_extract_config(config)
            for pv in visits:
                infos.append(self._insert_visit(pv, replace))
            for area in sorted(set((areas or {}).values())):
                self._set_area(area, [p for p, a in (areas or {}).items() if a == area])
        return infos

    def check_extracted(self, config: VisionConfig) -> ExtractConfig | None:
        """The file's extraction settings (None for a file without features yet); raises
        DatabaseError (`extract_mismatch`) where they are not how `config` extracts, for
        every command that stores or matches features to refuse alike."""
        stored = self.extract_config()
        if stored is not None and stored != config.extract:
            raise DatabaseError(extract_mismatch(self.path, stored, config))
        return stored

    def _check_extract_config(self, config: VisionConfig) -> None:
        if self.check_extracted(config) is None:
            self._conn.execute(
                "INSERT INTO meta VALUES ('extract_config', ?)",
                (config.extract.model_dump_json(),),
            )

    def check_intact(self) -> None:
        """Refuse a file SQLite's integrity check finds damaged (`damaged_error`, its
        first problem named). It reads every page: 6-7 s for a 680 MB file not in the page
        cache, 0.3 s for one that is, so it is for commands that read or write the whole
        file anyway (export, import), not a worker's start. An integrity check rather than
        a quick_check: the export reads its visits from the indexes alone, and only it
        finds an index that disagrees with its table (rows that would go missing)."""
        found = [r[0] for r in self._conn.execute("PRAGMA integrity_check(1)")]
        if found != ["ok"]:
            raise damaged_error(self.path, f"SQLite's integrity check: {one_line(found)}")

    def check_import(
        self, config: VisionConfig, visits: Sequence[tuple[str, str]], replace: bool
    ) -> None:
        """Refuse before anything is extracted what `write_visits` of these (place, visit)
        would refuse after, or should not write into: a damaged file (`check_intact`),
        another extraction, visits already stored (unless `replace`), a file read-only or
        locked by another process. Raises DatabaseError."""
        self.check_intact()
        self.check_extracted(config)
        taken = [f"{p}/{v}" for p, v in sorted(set(visits) & set(self.visits()))]
        if taken and not replace:
            if len(taken) == 1:
                what, them = f"visit {taken[0]} is", "it"
            else:
                what, them = f"{len(taken)} visits ({listed(taken, 5)}) are", "them"
            names = " ".join(taken) if len(taken) <= 5 else "PLACE/VISIT ..."
            raise DatabaseError(
                f"{what} already in {self.path}: import with --replace to replace {them}, or "
                f"`offload db remove {names} --db {self.path}` first"
            )
        with self._tx():
            pass  # the write lock can be had (read-only, locked: refused by name)

    def _insert_visit(self, pv: PreparedVisit, replace: bool) -> VisitInfo:
        from vision.camera import camera_differs

        c = self._conn
        c.execute("INSERT OR IGNORE INTO places(name) VALUES (?)", (pv.place,))
        place_id = c.execute("SELECT id FROM places WHERE name=?", (pv.place,)).fetchone()[0]
        old = c.execute(
            "SELECT id FROM visits WHERE place_id=? AND name=?", (place_id, pv.visit)
        ).fetchone()
        if old is not None:
            if not replace:
                raise DatabaseError(
                    f"visit {pv.place}/{pv.visit} is already in {self.path}: remove it first"
                    f" (`offload db remove {pv.place}/{pv.visit} --db {self.path}`)"
                )
            c.execute("DELETE FROM visits WHERE id=?", (old[0],))
        visit_id = c.execute(
            "INSERT INTO visits(place_id, name, created_at) VALUES (?, ?, ?)",
            (place_id, pv.visit, time.time()),
        ).lastrowid
        assert visit_id is not None  # a successful INSERT sets it
        total = kept = 0
        for h, data, f, keep in zip(pv.headings, pv.frames, pv.features, pv.keep, strict=True):
            set_id = c.execute(
                "INSERT INTO sets(visit_id, heading_deg, width, height, n_keypoints, n_kept,"
                " keypoints, descriptors, keep) VALUES (?,?,?,?,?,?,?,?,?)",
                (
                    visit_id,
                    h,
                    f.width,
                    f.height,
                    len(f),
                    int(keep.sum()),
                    f.keypoints.astype(np.float32).tobytes(),
                    f.descriptors.tobytes(),
                    keep.astype(np.uint8).tobytes(),
                ),
            ).lastrowid
            c.execute("INSERT INTO frames VALUES (?, ?, ?)", (set_id, frame_encoding(data), data))
            total += len(f)
            kept += int(keep.sum())
        if pv.measured is not None:
            self._store_measured(visit_id, pv.measured)
        if pv.camera is not None:
            self._store_camera(visit_id, pv.camera)
        return VisitInfo(
            place=pv.place,
            visit=pv.visit,
            sets=len(pv.headings),
            keypoints=total,
            keypoints_pruned=kept,
            camera_hfov_deg=None if pv.camera is None else pv.camera.hfov_deg,
            camera_hfov_closed=None if pv.camera is None else pv.camera.closed,
            assumed_hfov_deg=None if pv.measured is None else pv.measured.hfov_deg,
            camera_differs=pv.camera is not None
            and pv.measured is not None
            and camera_differs(pv.camera.hfov_deg, pv.measured.hfov_deg),
        )

    def store_headings(self, hfov_deg: float, wait_s: float = BUSY_TIMEOUT_S) -> int:
        """Store, at `hfov_deg`, the measured headings of every visit that has none at it (a
        worker that adopted its camera's field of view reads visits stored at the one it
        assumed when they were learnt), measured as a load measures them (vision.turns
        CACHE: after a load, nothing is measured twice). One transaction, waiting up to
        `wait_s` for another process's write lock (DatabaseError after); returns how many
        visits."""
        from vision.turns import CACHE, METHOD

        have = set(self._measured(hfov_deg))
        todo = {
            (r[1], r[2]): r[0]
            for r in self._conn.execute(
                "SELECT v.id, p.name, v.name FROM visits v JOIN places p ON p.id=v.place_id"
            )
            if r[0] not in have
        }
        if todo:
            with self._tx(wait_s):
                for key, group in groupby(self.sets(), key=lambda r: (r.place, r.visit)):
                    if key in todo:
                        headings = CACHE.get(list(group), hfov_deg)
                        self._store_measured(
                            todo[key], MeasuredHeadings(hfov_deg, METHOD, headings)
                        )
        return len(todo)

    def _store_camera(self, visit_id: int, camera: FovEstimate | None) -> None:
        self._conn.execute(
            "UPDATE visits SET camera_hfov_deg=?, camera_closed=? WHERE id=?",
            (
                None if camera is None else camera.hfov_deg,
                None if camera is None else int(camera.closed),
                visit_id,
            ),
        )

    def _store_measured(self, visit_id: int, m: MeasuredHeadings) -> None:
        self._conn.execute(
            "INSERT OR REPLACE INTO measured_headings VALUES (?, ?, ?, ?)",
            (visit_id, m.hfov_deg, m.method, np.asarray(m.headings, np.float64).tobytes()),
        )

    def prune(self, threshold: float = 0.35, step_deg: float = 10.0) -> DbStats:
        """Recompute every set's pruning flags (one transaction)."""
        with self._tx():
            for visit_id in [r[0] for r in self._conn.execute("SELECT id FROM visits")]:
                rows = self._conn.execute(
                    "SELECT id, heading_deg, descriptors FROM sets WHERE visit_id=?"
                    " ORDER BY heading_deg",
                    (visit_id,),
                ).fetchall()
                descs = [np.frombuffer(r[2], np.uint8).reshape(-1, 128) for r in rows]
                masks = keep_masks(descs, [r[1] for r in rows], threshold, step_deg)
                for (set_id, _, _), m in zip(rows, masks, strict=True):
                    self._conn.execute(
                        "UPDATE sets SET keep=?, n_kept=? WHERE id=?",
                        (m.astype(np.uint8).tobytes(), int(m.sum()), set_id),
                    )
        return self.stats()

    def reextract(self, config: VisionConfig) -> DbStats:
        """Re-extract every set from its stored frame with `config`, and measure each
        visit's headings again (one transaction)."""
        with self._tx():
            # measured from the old keypoints
            self._conn.execute("DELETE FROM measured_headings")
            visits = self._conn.execute(
                "SELECT v.id, p.name, v.name FROM visits v JOIN places p ON p.id=v.place_id"
            ).fetchall()
            for visit_id, place, visit in visits:
                rows = self._conn.execute(
                    "SELECT s.id, s.heading_deg, f.data FROM sets s JOIN frames f ON f.set_id=s.id"
                    " WHERE s.visit_id=? ORDER BY s.heading_deg",
                    (visit_id,),
                ).fetchall()
                images = [decode(r[2], f"set {r[0]}") for r in rows]
                feats = [extract(img, config.extract) for img in images]
                masks = keep_masks(
                    [f.descriptors for f in feats],
                    [r[1] for r in rows],
                    config.match.threshold,
                    config.score.step_deg,
                )
                if config.measures_turns:
                    from vision.camera import estimate_hfov

                    headings = [r[1] for r in rows]
                    loaders = [held(img) for img in images]
                    records = visit_records(place, visit, headings, loaders, feats, masks)
                    self._store_measured(visit_id, measure_headings(records, config.votes.hfov_deg))
                    self._store_camera(visit_id, estimate_hfov(records, config.votes.hfov_deg))
                for r, f, m in zip(rows, feats, masks, strict=True):
                    self._conn.execute(
                        "UPDATE sets SET n_keypoints=?, n_kept=?, keypoints=?, descriptors=?,"
                        " keep=? WHERE id=?",
                        (
                            len(f),
                            int(m.sum()),
                            f.keypoints.tobytes(),
                            f.descriptors.tobytes(),
                            m.astype(np.uint8).tobytes(),
                            r[0],
                        ),
                    )
            self._conn.execute(
                "INSERT OR REPLACE INTO meta VALUES ('extract_config', ?)",
                (config.extract.model_dump_json(),),
            )
        return self.stats()

    # --- reading --------------------------------------------------------------------
    def places(self) -> list[str]:
        return [r[0] for r in self._conn.execute("SELECT name FROM places ORDER BY name")]

    def visits(self) -> list[tuple[str, str]]:
        return [
            (r[0], r[1])
            for r in self._conn.execute(
                "SELECT p.name, v.name FROM visits v JOIN places p ON p.id=v.place_id"
                " ORDER BY p.name, v.name"
            )
        ]

    def visit_keypoints(self, pruned: bool) -> dict[tuple[str, str], int]:
        """Each visit's keypoints, those pruning keeps where `pruned`: the rows a model of
        the database holds for it (vision.session), counted without reading a descriptor."""
        count = "sum(s.n_kept)" if pruned else "sum(s.n_keypoints)"
        rows = self._conn.execute(
            f"SELECT p.name, v.name, {count} FROM sets s JOIN visits v ON v.id=s.visit_id"
            " JOIN places p ON p.id=v.place_id GROUP BY v.id"
        )
        return {(r[0], r[1]): int(r[2]) for r in rows}

    def cameras(self) -> list[tuple[str, str, float, bool]]:
        """(place, visit, field of view, closed) of every visit whose sweep measured its
        camera's field of view when it was written (vision.camera)."""
        return [
            (r[0], r[1], float(r[2]), bool(r[3]))
            for r in self._conn.execute(
                "SELECT p.name, v.name, v.camera_hfov_deg, v.camera_closed FROM visits v"
                " JOIN places p ON p.id=v.place_id WHERE v.camera_hfov_deg IS NOT NULL"
                " ORDER BY p.name, v.name"
            )
        ]

    def areas(self) -> dict[str, str]:
        """place -> area, for the places that belong to one."""
        rows = self._conn.execute("SELECT name, area FROM places WHERE area IS NOT NULL")
        return {r[0]: r[1] for r in rows}

    def set_area(self, area: str | None, places: Sequence[str]) -> dict[str, str]:
        """Put `places` in `area` (None: in none), all or none of them: a place not in
        the database is refused by name. Returns the areas after."""
        with self._tx():
            self._set_area(area, places)
        return self.areas()

    def _set_area(self, area: str | None, places: Sequence[str]) -> None:
        if area is not None and not area.strip():
            raise DatabaseError("an area needs a name (or none, to take places out of theirs)")
        if area is not None and not is_area_name(area):
            # an area's name is shown in robotctl's line a frame and a dataset's JSON
            raise DatabaseError(f"bad area name {area!r}: {AREA_RULE}")
        c = self._conn
        known = {r[0] for r in c.execute("SELECT name FROM places")}
        unknown = sorted(set(places) - known)
        if unknown:
            raise DatabaseError(
                f"no place {', '.join(map(repr, unknown))} in {self.path}: teach it first"
                f" (it holds {listed(sorted(known), 10) or 'no place yet'})"
            )
        c.executemany("UPDATE places SET area=? WHERE name=?", [(area, p) for p in places])

    def remove(self, names: Sequence[str]) -> list[tuple[str, str]]:
        """Remove visits ("place/visit") and whole places ("place") in one transaction,
        with their sets, frames and measured headings; a name the database lacks is
        refused by name and nothing is removed. A place left without visits goes too (and
        with it its area). Returns the (place, visit) pairs removed."""
        stored = self.visits()
        gone: list[tuple[str, str]] = []
        unknown = []
        for name in names:
            place, _, visit = name.partition("/")
            hit = [k for k in stored if k[0] == place and (not visit or k[1] == visit)]
            if not hit:
                unknown.append(name)
            gone.extend(k for k in hit if k not in gone)
        if unknown:
            raise DatabaseError(
                f"no {' or '.join(map(repr, unknown))} in {self.path} (name a place, or a"
                f" visit as place/visit: `offload db stats --db {self.path}` lists them)"
            )
        with self._tx():
            c = self._conn
            for place, visit in gone:
                c.execute(
                    "DELETE FROM visits WHERE name=? AND place_id=(SELECT id FROM places"
                    " WHERE name=?)",
                    (visit, place),
                )
            c.execute("DELETE FROM places WHERE id NOT IN (SELECT place_id FROM visits)")
        return gone

    def compact(self) -> tuple[int, int]:
        """Give the pages freed by removals back to the file system (VACUUM, then the
        write-ahead log checkpointed and truncated); a worker serving the file keeps
        reading it meanwhile. Returns the bytes on disk (file and log) before and after.
        Raises DatabaseError saying so where another process holds a read (or the write
        lock) for longer than BUSY_TIMEOUT_S: the file is then not compacted."""
        before = self._bytes_on_disk()
        # A reader's snapshot keeps the log from being checkpointed (the checkpoint says
        # busy, it does not raise): VACUUM would then only add a copy of the whole file to
        # the log, and the file would grow. So the log is checkpointed first.
        kept = "not compacted (later learns reuse its freed pages)"
        self._checkpoint(kept)
        try:
            self._conn.execute("VACUUM")
        except sqlite3.OperationalError as err:
            if is_full(err):  # VACUUM writes a whole copy of the file first
                raise full_error(self.path) from err
            if not is_busy(err):
                raise
            raise self._busy_error(kept) from err
        self._checkpoint(
            "compacted into its write-ahead log only (the file shrinks once the"
            " other process closes it)"
        )
        return before, self._bytes_on_disk()

    def backup(self, out: Path) -> None:
        """A copy of the file at `out` (a new file), taken while workers serve and learn
        into it (vision.db_file.backup); refused where the file is damaged, as an
        export is, so a backup is never a damaged one mistaken for good."""
        self.check_intact()
        try:
            backup(self._conn, out)
        except FileExistsError as err:
            raise DatabaseError(f"{out}: already exists (back up into a new file)") from err

    def _checkpoint(self, outcome: str) -> None:
        busy, _, _ = self._conn.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
        if busy:
            raise self._busy_error(outcome)

    def _busy_error(self, outcome: str) -> DatabaseError:
        return DatabaseError(
            f"{self.path}: {outcome}: another process has it open (a read or a write held for"
            f" over {BUSY_TIMEOUT_S:g} s); {self._bytes_on_disk() / 1e6:.1f} MB on disk"
        )

    def _bytes_on_disk(self) -> int:
        files = (self.path, wal_path(self.path))
        return sum(f.stat().st_size for f in files if f.exists())

    def schema_version(self) -> int:
        """The file's own schema version (PRAGMA user_version), older than SCHEMA_VERSION
        where it was opened `read_only` and not migrated."""
        return int(self._conn.execute("PRAGMA user_version").fetchone()[0])

    def extract_config(self) -> ExtractConfig | None:
        row = self._conn.execute("SELECT value FROM meta WHERE key='extract_config'").fetchone()
        return None if row is None else ExtractConfig.model_validate_json(row[0])

    def sets(self, hfov_deg: float | None = None) -> list[SetRecord]:
        """Every set in (place, visit, heading) order; with `hfov_deg`, each carries the
        heading measured for that field of view where the database holds it (measured by
        this program's vision.turns METHOD, for every set of the visit)."""
        rows = self._conn.execute(
            "SELECT p.name, v.name, s.heading_deg, s.keypoints, s.descriptors, s.keep,"
            " s.width, s.height, s.id, s.visit_id"
            " FROM sets s JOIN visits v ON v.id=s.visit_id JOIN places p ON p.id=v.place_id"
            " ORDER BY p.name, v.name, s.heading_deg"
        ).fetchall()
        measured = {} if hfov_deg is None else self._measured(hfov_deg)
        out: list[SetRecord] = []
        # the rows of a visit are consecutive, in heading order like its stored headings
        for visit_id, group in groupby(rows, key=lambda r: r[9]):
            visit = list(group)
            m = measured.get(visit_id)
            if m is not None and m.size != len(visit):
                m = None
            out.extend(
                SetRecord(
                    r[0],
                    r[1],
                    float(r[2]),
                    np.frombuffer(r[3], np.float32).reshape(-1, 6),
                    np.frombuffer(r[4], np.uint8).reshape(-1, 128),
                    np.frombuffer(r[5], np.uint8).astype(bool),
                    int(r[6]),
                    int(r[7]),
                    partial(self._set_image, int(r[8])),
                    None if m is None else float(m[k]),
                )
                for k, r in enumerate(visit)
            )
        return out

    def _measured(self, hfov_deg: float) -> dict[int, np.ndarray]:
        from vision.turns import METHOD

        return {
            r[0]: np.frombuffer(r[1], np.float64)
            for r in self._conn.execute(
                "SELECT visit_id, headings FROM measured_headings WHERE hfov_deg=? AND method=?",
                (hfov_deg, METHOD),
            )
        }

    def _set_image(self, set_id: int) -> np.ndarray | None:
        """A set's stored frame, decoded (None if the database no longer holds it)."""
        row = self._conn.execute("SELECT data FROM frames WHERE set_id=?", (set_id,)).fetchone()
        return None if row is None else decode(bytes(row[0]), f"{self.path} set {set_id}")

    def visit_headings(self) -> list[tuple[str, str, list[float]]]:
        """(place, visit, its sets' headings in order) of every visit."""
        rows = self._conn.execute(
            "SELECT p.name, v.name, s.heading_deg FROM sets s JOIN visits v ON v.id=s.visit_id"
            " JOIN places p ON p.id=v.place_id ORDER BY p.name, v.name, s.heading_deg"
        )
        return [
            (place, visit, [r[2] for r in group])
            for (place, visit), group in groupby(rows, key=lambda r: (r[0], r[1]))
        ]

    def visit_frames(self, place: str, visit: str) -> list[bytes]:
        """The stored images of one visit, in heading order, as they were sent."""
        rows = self._conn.execute(
            "SELECT f.data FROM frames f JOIN sets s ON s.id=f.set_id JOIN visits v"
            " ON v.id=s.visit_id JOIN places p ON p.id=v.place_id WHERE p.name=? AND v.name=?"
            " ORDER BY s.heading_deg",
            (place, visit),
        )
        return [bytes(r[0]) for r in rows]

    def frame(self, place: str, visit: str, heading_deg: float) -> bytes:
        row = self._conn.execute(
            "SELECT f.data FROM frames f JOIN sets s ON s.id=f.set_id JOIN visits v"
            " ON v.id=s.visit_id JOIN places p ON p.id=v.place_id WHERE p.name=? AND v.name=?"
            " AND abs(s.heading_deg - ?) < 1e-6",
            (place, visit, heading_deg),
        ).fetchone()
        if row is None:
            raise DatabaseError(f"no frame {place}/{visit} at {heading_deg:g} deg in {self.path}")
        return bytes(row[0])

    def stats(self) -> DbStats:
        from vision.turns import METHOD

        c = self._conn
        one: Callable[[str], int] = lambda sql: c.execute(sql).fetchone()[0] or 0  # noqa: E731
        cfg = self.extract_config()
        # the database's own files (its -wal, -shm), not the search graph file beside it,
        # which stats reports apart (offload.cli_db)
        graph = graph_path(self.path).name
        size = sum(
            p.stat().st_size
            for p in self.path.parent.glob(self.path.name + "*")
            if not p.name.startswith(graph)
        )
        return DbStats(
            places=one("SELECT count(*) FROM places"),
            visits=one("SELECT count(*) FROM visits"),
            sets=one("SELECT count(*) FROM sets"),
            keypoints=one("SELECT sum(n_keypoints) FROM sets"),
            keypoints_pruned=one("SELECT sum(n_kept) FROM sets"),
            bytes=size,
            visits_measured=one(
                f"SELECT count(DISTINCT visit_id) FROM measured_headings WHERE method={METHOD:d}"
            ),
            areas=self.areas(),
            place_visits={
                p: [v for _, v in group] for p, group in groupby(self.visits(), key=lambda k: k[0])
            },
            extract_config=None if cfg is None else cfg.model_dump(),
        )

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None  # type: ignore[assignment]

    def __enter__(self) -> KeypointDB:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
