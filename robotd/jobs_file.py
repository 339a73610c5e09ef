"""The job store's SQLite file: opened as the queue needs it, its schema, and what is refused.

`open_jobs_db` opens (or makes) the file in WAL mode with FULL synchronous writes, so an
acknowledged state change survives a power cut; before anything is written it refuses, with
a DatabaseError naming the file and what to do, one SQLite finds damaged (``quick_check``),
one a newer robotd made (``PRAGMA user_version`` above SCHEMA_VERSION) and one whose jobs
table lacks this robotd's columns; and which jobs' params this robotd can run (PARAMS; a
newer robotd's new kinds and keys are refused, `not_understood`, as the schema is not
bumped for them). robotd.jobs (JobStore) keeps the connection.
"""

from __future__ import annotations

import contextlib
import sqlite3
from pathlib import Path
from typing import Any

from robotd.diskspace import full_message, is_read_only, read_only_message
from robotd.errors import DatabaseBusyError, DatabaseError, DiskFullError, StorePermissionError
from vision.db_file import BUSY_TIMEOUT_S, is_busy, is_full, one_line

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    kind TEXT NOT NULL,
    params TEXT NOT NULL,
    state TEXT NOT NULL,
    created_s REAL NOT NULL,
    started_s REAL,
    finished_s REAL,
    attempts INTEGER NOT NULL DEFAULT 0,
    interruptions INTEGER NOT NULL DEFAULT 0,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    progress TEXT NOT NULL DEFAULT '{}',
    result TEXT,
    error TEXT
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs(state, id);
"""
SCHEMA_VERSION = 1  # PRAGMA user_version; 0 is a file made before it was set, the same schema
_COLUMNS = {
    "id", "kind", "params", "state", "created_s", "started_s", "finished_s", "attempts",
    "interruptions", "cancel_requested", "progress", "result", "error",
}  # fmt: skip
_MOVE_ASIDE = "stop robotd and move it aside (robotd then starts an empty queue)"

# The params each kind is run by (robotd.commands makes them; robotd.sweep and
# robotd.executor read them). A job left queued or interrupted by a newer robotd, before a
# rollback, may hold a key this one does not know (a new sweep order, say): run by this
# one it would not be what was asked, without a word, so `recover` fails it, naming why.
PARAMS = {
    "learn": frozenset({"sweep_id", "full", "frames", "step_deg", "place", "visit"}),
    "localise": frozenset({"sweep_id", "full", "frames", "step_deg", "coarse_deg", "stop_on"}),
    "rotate": frozenset({"angle_deg"}),
}


def not_understood(kind: str, params: dict[str, Any]) -> str | None:
    """Why this robotd cannot run a job of `kind` with `params` as it was asked (a kind or
    a key a newer robotd queued it with), or None."""
    if kind not in PARAMS:
        return f"a {kind!r} job, which this robotd does not know (expected {', '.join(PARAMS)})"
    unknown = sorted(set(params) - PARAMS[kind])
    if not unknown:
        return None
    keys = ", ".join(unknown)
    return f"its params hold {keys}, which this robotd's {kind} does not know"


def open_jobs_db(path: str | Path) -> sqlite3.Connection:
    """The job store at `path` (``:memory:`` for none on disk), its folder made, the schema
    in place: rows as sqlite3.Row, autocommit (the store begins its own transactions), for
    any thread (the store locks). Raises DatabaseError naming the file: DiskFullError where
    the disk holding it is full, StorePermissionError where it may not be written."""
    companions = [Path(f"{path}-wal"), Path(f"{path}-shm")]
    had = [p.exists() for p in companions]
    try:
        if str(path) != ":memory:":
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        db = sqlite3.connect(
            str(path), isolation_level=None, check_same_thread=False, timeout=BUSY_TIMEOUT_S
        )
    except (OSError, sqlite3.Error) as err:
        if is_full(err, Path(path).parent):
            raise DiskFullError(full_message(Path(path), f"cannot open {path}: {err}")) from err
        raise DatabaseError(f"cannot open the job store {path}: {err}") from err
    try:
        db.row_factory = sqlite3.Row
        db.execute("PRAGMA journal_mode=WAL")
        # FULL: an acknowledged state change survives a power cut, not just a crash.
        db.execute("PRAGMA synchronous=FULL")
        # A checkpoint after every commit (SQLite's own, passive: a failed one is left for the
        # next) keeps the file whole and the WAL read to its end, so the next write starts the
        # WAL again over blocks it already has: a cancel or stop on a full disk then needs no
        # new space (it used to fail, the WAL growing by every write until 1000 pages).
        db.execute("PRAGMA wal_autocheckpoint=1")
        _check_file(db, Path(path))
        db.executescript(_SCHEMA)
        db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
    except (sqlite3.Error, DatabaseError) as err:
        db.close()
        if isinstance(err, DatabaseError):
            raise
        if is_busy(err):
            # a transient state, not a damaged file: moving it aside would lose the queue
            raise DatabaseBusyError(
                f"the job store {path} is locked by another process (waited "
                f"{BUSY_TIMEOUT_S:g} s; `fuser {path}` names it): let it finish or stop it, "
                "then start robotd again (systemd does, after RestartSec)"
            ) from err
        if getattr(err, "sqlite_errorcode", 0) & 0xFF in (
            sqlite3.SQLITE_CORRUPT,
            sqlite3.SQLITE_NOTADB,
        ):
            # SQLite's own verdict, met before quick_check could give one
            raise DatabaseError(f"the job store {path} is damaged ({err}): {_MOVE_ASIDE}") from err
        if is_full(err, Path(path).parent):
            # clears once space is freed: exit 1 (systemd starts robotd again), the queue kept
            raise DiskFullError(
                full_message(Path(path), f"cannot open the job store {path}: {err}")
            ) from err
        if is_read_only(err):
            _drop_new_companions(companions, had)
            raise StorePermissionError(read_only_message(Path(path), str(err))) from err
        raise DatabaseError(
            f"cannot open the job store {path}: {err}; if it is damaged, {_MOVE_ASIDE}"
        ) from err
    return db


def store_error(path: Path, err: sqlite3.Error) -> DatabaseError:
    """A write or read of the open job store at `path` that failed, as robotd's error: a
    full disk (DiskFullError: robotd holds the job and goes on) and a file made read-only
    under it (StorePermissionError) said as such, anything else naming the file."""
    if is_full(err, path.parent):
        return DiskFullError(full_message(path, f"job store {path}: {err}"))
    if is_read_only(err):
        return StorePermissionError(read_only_message(path, str(err)))
    return DatabaseError(f"job store {path}: {err}")


def _drop_new_companions(companions: list[Path], had: list[bool]) -> None:
    """Remove the -wal and -shm files this failed open made (SQLite gives them the mode of
    the read-only file, so they would stay read-only once the file is fixed). Only an empty
    -wal, with its -shm, goes: nothing was written to it, and -shm is rebuilt from it."""
    wal, shm = companions
    if had[0] or had[1] or not wal.exists() or wal.stat().st_size:
        return
    for f in (wal, shm):
        # a folder robotd may not write keeps them: the message names them all the same
        with contextlib.suppress(OSError):
            f.unlink()


def _check_file(db: sqlite3.Connection, path: Path) -> None:
    """Refuse a file robotd cannot use before anything is written to it: one SQLite
    finds damaged, or one a newer robotd made (its rows may mean something else)."""
    found = db.execute("PRAGMA quick_check").fetchone()[0]
    if found != "ok":
        raise DatabaseError(f"the job store {path} is damaged ({one_line([found])}): {_MOVE_ASIDE}")
    version = int(db.execute("PRAGMA user_version").fetchone()[0])
    if version > SCHEMA_VERSION:
        raise DatabaseError(
            f"the job store {path} has schema version {version}, newer than this "
            f"robotd's {SCHEMA_VERSION} (written by a newer robotd): run that one, or "
            f"{_MOVE_ASIDE}"
        )
    cols = {r["name"] for r in db.execute("PRAGMA table_info(jobs)")}
    if cols and not cols >= _COLUMNS:
        raise DatabaseError(
            f"the job store {path} has a jobs table without "
            f"{', '.join(sorted(_COLUMNS - cols))}: not this robotd's; {_MOVE_ASIDE}"
        )
