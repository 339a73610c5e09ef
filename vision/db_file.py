"""The SQLite file under a keypoint database: whether a path can hold one, opening it
(read-only where it cannot be written), telling ours from another program's file before
anything is written into it, and transactions that name a lock held elsewhere.
`vision.database.KeypointDB` is built on these; every error is a DatabaseError naming the
file and what is wrong."""

from __future__ import annotations

import os
import sqlite3
from pathlib import Path
from types import TracebackType

from robotd.errors import DatabaseError

# the tables of every schema version: a file lacking one is some other program's
KEYPOINT_TABLES = frozenset({"meta", "places", "visits", "sets", "frames"})
# How long a write waits for another process's. A worker storing a learn holds the write
# lock for 0.6-0.7 s (docs/offload.md, 288 visits), so a few seconds wait that out with
# room to spare; a longer holder (an import writing, a reextract, a stray BEGIN) would keep
# a command silent for as long, so after this it is refused naming the file instead.
BUSY_TIMEOUT_S = 5.0


def check_path(path: Path, create: bool = True) -> None:
    """Refuse, naming what is wrong, a path that cannot hold a keypoint database file: a
    directory, a missing folder, no file where none is to be created (`create` False), or
    a read-only folder to create one in. Raises DatabaseError."""
    if path.is_dir():
        raise DatabaseError(f"{path} is a directory, not a keypoint database file")
    if path.exists():
        return
    if not path.parent.is_dir():
        what = f"cannot create {path}" if create else f"no keypoint database at {path}"
        raise DatabaseError(f"{what}: there is no folder {path.parent}")
    if not create:
        raise DatabaseError(f"no keypoint database at {path}")
    if not os.access(path.parent, os.W_OK):
        raise DatabaseError(f"cannot create {path}: its folder {path.parent} is read-only")


def writable(path: Path) -> bool:
    # a WAL file is written beside: its folder must take the -wal and -shm files
    return os.access(path.parent, os.W_OK) and (not path.exists() or os.access(path, os.W_OK))


def wal_path(path: Path) -> Path:
    return path.with_name(path.name + "-wal")


def is_busy(err: sqlite3.Error) -> bool:
    """Whether SQLite gave up waiting for another process's lock (SQLITE_BUSY and its
    extended codes)."""
    return getattr(err, "sqlite_errorcode", 0) & 0xFF == sqlite3.SQLITE_BUSY


def locked_error(path: Path, waited_s: float = BUSY_TIMEOUT_S) -> DatabaseError:
    return DatabaseError(
        f"{path} is locked by another process (waited {waited_s:g} s for its write lock:"
        " a worker storing a learn, another `offload db` command?): nothing was changed; try"
        " again when it is done"
    )


def connect(path: Path, read_only: bool) -> sqlite3.Connection:
    """A connection to `path`: read-write, or read-only where it cannot be written."""
    if not read_only:
        return sqlite3.connect(path, isolation_level=None, timeout=BUSY_TIMEOUT_S)
    # A WAL file's readers share its -shm beside it. Where the folder is read-only and
    # holds no -wal, no process can have written the file since it was last closed nor
    # write it now (a writer needs the -wal), so it is read as immutable: no -shm needed
    immutable = not os.access(path.parent, os.W_OK) and not wal_path(path).exists()
    uri = path.resolve().as_uri() + "?mode=ro" + ("&immutable=1" if immutable else "")
    return sqlite3.connect(uri, uri=True, isolation_level=None, timeout=BUSY_TIMEOUT_S)


def check_kind(conn: sqlite3.Connection, path: Path, read_only: bool) -> bool:
    """Refuse a file that is not a keypoint database; True for one to initialise (new,
    or SQLite without tables)."""
    try:
        version = conn.execute("PRAGMA user_version").fetchone()[0]
        tables = {
            r[0]
            for r in conn.execute(
                "SELECT name FROM sqlite_master WHERE type='table' AND name NOT LIKE 'sqlite_%'"
            )
        }
    except sqlite3.DatabaseError as err:
        if err.sqlite_errorcode == sqlite3.SQLITE_NOTADB:
            raise DatabaseError(f"{path} is not a keypoint database (not an SQLite file)") from err
        if read_only and err.sqlite_errorcode & 0xFF == sqlite3.SQLITE_CANTOPEN:
            raise DatabaseError(
                f"{path} is read-only here and cannot be read: its write-ahead log "
                f"{wal_path(path).name} holds writes a process did not close, and reading"
                f" them needs {path.name}-shm beside it; open it once where its folder"
                " is writable"
            ) from err
        raise
    if version == 0 and not tables:
        return True
    if not KEYPOINT_TABLES.issubset(tables):
        held = sorted(tables)
        shown = ", ".join(held[:6]) + (f" and {len(held) - 6} more" if len(held) > 6 else "")
        raise DatabaseError(
            f"{path} is not a keypoint database (it holds tables {shown}): "
            "name another file, or a new one"
        )
    return False


class Transaction:
    """BEGIN IMMEDIATE ... COMMIT, or ROLLBACK on any exception; another process's lock
    held past `wait_s` (the connection's BUSY_TIMEOUT_S unless given) is a DatabaseError
    naming the file."""

    def __init__(
        self, conn: sqlite3.Connection, path: Path, wait_s: float = BUSY_TIMEOUT_S
    ) -> None:
        self.conn = conn
        self.path = path
        self.wait_s = wait_s

    def __enter__(self) -> sqlite3.Connection:
        # the write lock is waited for at BEGIN: another wait than the connection's is set
        # for it alone, and the connection's put back whatever BEGIN did
        other = self.wait_s != BUSY_TIMEOUT_S
        if other:
            self.conn.execute(f"PRAGMA busy_timeout = {int(self.wait_s * 1000)}")
        try:
            self.conn.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as err:
            if is_busy(err):
                raise locked_error(self.path, self.wait_s) from err
            raise
        finally:
            if other:
                self.conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
        return self.conn

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        if et is not None:
            self.conn.execute("ROLLBACK")
            return
        try:
            self.conn.execute("COMMIT")
        except sqlite3.OperationalError as err:
            if self.conn.in_transaction:
                self.conn.execute("ROLLBACK")
            if is_busy(err):
                raise locked_error(self.path) from err
            raise
