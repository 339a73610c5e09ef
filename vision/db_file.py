"""The SQLite file under a keypoint database: whether a path can hold one, opening it
(read-only where it cannot be written), telling ours from another program's file before
anything is written into it, transactions that name a lock held elsewhere or a full disk
(`full_error`), a copy taken while it is served, and a file SQLite finds damaged (any
statement, any row read: `damaged_error`). `vision.database.KeypointDB` is built on these;
every error is a DatabaseError naming the file and what is wrong. `is_full` is the one rule
for a full disk, for the keypoint database and offload's exit codes as for robotd's job
store, state and spool (robotd.diskspace says and checks the rest)."""

from __future__ import annotations

import contextlib
import errno
import functools
import os
import sqlite3
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from types import TracebackType
from typing import Any, TypeVar, cast

from robotd.errors import DatabaseBusyError, DatabaseError, DiskFullError
from robotd.words import listed

# the tables of every schema version: a file lacking one is some other program's
KEYPOINT_TABLES = frozenset({"meta", "places", "visits", "sets", "frames"})
# How long a write waits for another process's. A worker storing a learn holds the write
# lock for 0.6-0.7 s (docs/offload.md, 288 visits), so a few seconds wait that out with
# room to spare; a longer holder (an import writing, a reextract, a stray BEGIN) would keep
# a command silent for as long, so after this it is refused naming the file instead.
BUSY_TIMEOUT_S = 5.0
# Below this a SQLite I/O error on the file's file system is taken for a full disk (a page
# or two of the WAL).
NEARLY_FULL_BYTES = 64 << 10
_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)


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


def locked_error(path: Path, waited_s: float = BUSY_TIMEOUT_S) -> DatabaseBusyError:
    """Another process held the file's lock past `waited_s`: a DatabaseBusyError, which
    `offload` exits 75 for (try again later), not 2 (the command is wrong)."""
    return DatabaseBusyError(
        f"{path} is locked by another process (waited {waited_s:g} s for its write lock:"
        " a worker storing a learn, another `offload db` command?): nothing was changed; try"
        " again when it is done"
    )


def file_system(path: Path) -> os.statvfs_result | None:
    """os.statvfs of the file system holding `path` (or its nearest existing parent, for a
    file yet to be made); None where it cannot be asked."""
    for p in (Path(path), *Path(path).parents):
        with contextlib.suppress(OSError):
            return os.statvfs(p)
    return None


def free_bytes(path: Path) -> int | None:
    """Bytes an unprivileged user may still write on the file system holding `path` (or
    its nearest existing parent); None where it cannot be asked."""
    st = file_system(path)
    return None if st is None else st.f_bavail * st.f_frsize


def is_full(err: BaseException, path: Path | None = None) -> bool:
    """Whether `err`, or an error down its chain (what it was raised from, or while
    handling, unless raised `from None`), is a full disk: a DiskFullError (robotd's, or
    `full_error`'s: said already), ENOSPC or EDQUOT, SQLITE_FULL ("database or disk is
    full": a write that found no space), SQLITE_IOERR_SHMSIZE (the -shm beside a WAL file
    could not be grown: opening it on a full disk), or, given the `path` written, any other
    SQLite I/O error while the file system holding it has less than NEARLY_FULL_BYTES free.
    The one rule for both sides: the keypoint database (`full_error`, which offload answers
    busy or exits 1 for) and robotd's job store, state and spool (robotd holds the job)."""
    seen: set[int] = set()
    at: BaseException | None = err
    while at is not None and id(at) not in seen:  # a chain set by hand may loop
        seen.add(id(at))
        if isinstance(at, DiskFullError):
            return True
        if isinstance(at, OSError) and at.errno in _FULL_ERRNOS:
            return True
        if isinstance(at, sqlite3.Error):
            code = getattr(at, "sqlite_errorcode", 0)
            if code & 0xFF == sqlite3.SQLITE_FULL or code == sqlite3.SQLITE_IOERR_SHMSIZE:
                return True
            if code & 0xFF == sqlite3.SQLITE_IOERR and path is not None:
                free = free_bytes(path)
                if free is not None and free < NEARLY_FULL_BYTES:
                    return True
        suppressed = at.__cause__ is None and at.__suppress_context__
        at = None if suppressed else (at.__cause__ or at.__context__)
    return False


def full_error(path: Path, then: str = "try again") -> DiskFullError:
    """The refusal of a write the disk holding `path` has no room for, saying to free space
    and `then`. SQLite rolled the transaction back whole, so the file is as it was: a
    refusal for a while, not for good; the worker answers it `busy` and keeps the learn for
    its robot's retry. A DiskFullError (a DatabaseError), so a caller tells it by its type
    (`is_full` does too) rather than by its chain."""
    return DiskFullError(
        f"the disk holding the keypoint database {path} is full: nothing was written (the"
        f" database is as it was); free space on it (df {path.parent}) and {then}"
    )


def is_damaged(err: BaseException) -> bool:
    """Whether SQLite found the file damaged (SQLITE_CORRUPT and its extended codes:
    "database disk image is malformed"): its own error, or the DatabaseError a statement
    raised from it (`damaged_error`)."""
    said = err.__cause__ if isinstance(err, DatabaseError) else err
    return (
        isinstance(said, sqlite3.DatabaseError)
        and getattr(said, "sqlite_errorcode", 0) & 0xFF == sqlite3.SQLITE_CORRUPT
    )


def damaged_error(path: Path, found: str) -> DatabaseError:
    """The refusal of a file SQLite found damaged; `found` is what it said."""
    return DatabaseError(
        f"the keypoint database {path} is damaged ({found}): with no worker serving it, "
        "restore it from a backup or an export (`offload db import EXPORT --db NEW`), or "
        "move it aside (`offload serve` then starts an empty one)"
    )


def one_line(verdict: Iterable[str]) -> str:
    """SQLite's integrity_check or quick_check rows (each may hold several lines) as one
    line: its problems joined by '; ', without its '*** in database main ***' headings."""
    rows = list(verdict)
    lines = [x.strip() for row in rows for x in row.splitlines()]
    return "; ".join(x for x in lines if x and not x.startswith("***")) or "; ".join(rows)


def _raise_if_damaged(err: sqlite3.DatabaseError, path: Path) -> None:
    if is_damaged(err):
        raise damaged_error(path, f"SQLite: {err}") from err


_Method = TypeVar("_Method", bound=Callable[..., Any])


def _naming_damage(method: _Method) -> _Method:
    """`method` of a cursor, with SQLite finding the file damaged turned into
    `damaged_error`; every other error (a lock held elsewhere: OperationalError) is left
    as it is, for its own handling."""

    @functools.wraps(method)
    def call(self: _Cursor, *args: Any) -> Any:
        try:
            return method(self, *args)
        except sqlite3.DatabaseError as err:
            _raise_if_damaged(err, self.path)
            raise

    return cast("_Method", call)


class _Cursor(sqlite3.Cursor):
    """A cursor whose statements and rows read name a damaged file (`_naming_damage`)."""

    path: Path
    execute = _naming_damage(sqlite3.Cursor.execute)
    executemany = _naming_damage(sqlite3.Cursor.executemany)
    executescript = _naming_damage(sqlite3.Cursor.executescript)
    fetchone = _naming_damage(sqlite3.Cursor.fetchone)
    fetchmany = _naming_damage(sqlite3.Cursor.fetchmany)
    fetchall = _naming_damage(sqlite3.Cursor.fetchall)
    __next__ = _naming_damage(sqlite3.Cursor.__next__)


class _Connection(sqlite3.Connection):
    """A connection to the keypoint database at `path` whose `execute`, `executemany` and
    `executescript` run on a `_Cursor`: the one place where SQLite finding the file
    damaged, at whichever statement or row, becomes a DatabaseError naming the file."""

    path: Path

    def _cursor(self) -> _Cursor:
        cur = self.cursor(_Cursor)  # as cursor() makes one: the row factory copied
        cur.path = self.path
        return cur

    def execute(self, sql: str, parameters: Any = (), /) -> sqlite3.Cursor:
        return self._cursor().execute(sql, parameters)

    def executemany(self, sql: str, parameters: Any, /) -> sqlite3.Cursor:
        return self._cursor().executemany(sql, parameters)

    def executescript(self, sql_script: str, /) -> sqlite3.Cursor:
        return self._cursor().executescript(sql_script)


def connect(path: Path, read_only: bool) -> sqlite3.Connection:
    """A connection to `path`: read-write, or read-only where it cannot be written. A
    statement or row that SQLite finds damaged raises `damaged_error`."""
    if not read_only:
        conn = sqlite3.connect(
            path, isolation_level=None, timeout=BUSY_TIMEOUT_S, factory=_Connection
        )
    else:
        # A WAL file's readers share its -shm beside it. Where the folder is read-only and
        # holds no -wal, no process can have written the file since it was last closed nor
        # write it now (a writer needs the -wal), so it is read as immutable: no -shm needed
        immutable = not os.access(path.parent, os.W_OK) and not wal_path(path).exists()
        uri = path.resolve().as_uri() + "?mode=ro" + ("&immutable=1" if immutable else "")
        conn = sqlite3.connect(
            uri, uri=True, isolation_level=None, timeout=BUSY_TIMEOUT_S, factory=_Connection
        )
    conn.path = path
    return conn


def backup(conn: sqlite3.Connection, out: Path) -> None:
    """A copy of `conn`'s database at `out` as it stood at one moment (SQLite's online
    backup, in one step: a worker may learn into the file meanwhile, and its write-ahead
    log, which a `cp` of the file alone leaves behind, is in the copy). Written beside
    `out` and linked into place, so a copy cut short leaves nothing and an `out` made
    meanwhile is not overwritten (FileExistsError)."""
    staging = out.with_name(f".{out.name}.partial-{os.getpid()}")
    try:
        dest = sqlite3.connect(staging)
        try:
            conn.backup(dest)
        finally:
            dest.close()
        os.link(staging, out)
    finally:
        staging.unlink(missing_ok=True)


def use_wal(conn: sqlite3.Connection, path: Path) -> None:
    """Put the file in write-ahead-log mode (readers and one writer at once). Switching a
    new file takes its exclusive lock, and SQLite answers "locked" at once, without waiting
    the busy timeout, where another process opening it too holds a lock: two workers
    started together on a new database. So it is tried again for BUSY_TIMEOUT_S, then
    `locked_error`."""
    deadline = time.monotonic() + BUSY_TIMEOUT_S
    while True:
        try:
            conn.execute("PRAGMA journal_mode=WAL")
            return
        except sqlite3.OperationalError as err:
            if not is_busy(err):
                raise
            if time.monotonic() > deadline:
                raise locked_error(path) from err
            time.sleep(0.02)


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
            if _has_sqlite_magic(path):  # an SQLite file past its first 16 bytes: damaged
                raise damaged_error(path, f"SQLite: {err}") from err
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
        shown = listed(sorted(tables), 6)
        raise DatabaseError(
            f"{path} is not a keypoint database (it holds tables {shown}): "
            "name another file, or a new one"
        )
    return False


def _has_sqlite_magic(path: Path) -> bool:
    try:
        with path.open("rb") as f:
            return f.read(16) == b"SQLite format 3\x00"
    except OSError:
        return False


class Transaction:
    """BEGIN IMMEDIATE ... COMMIT, or ROLLBACK on any exception, which goes on as it was
    raised; another process's lock held past `wait_s` (the connection's BUSY_TIMEOUT_S
    unless given) is `locked_error`, and a disk with no room for the write, at any
    statement or at COMMIT, `full_error` (a DiskFullError): DatabaseErrors naming the
    file."""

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
            if is_full(err):
                raise full_error(self.path) from err
            raise
        finally:
            if other:
                self.conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
        return self.conn

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        if et is not None:
            rollback(self.conn)
            if isinstance(ev, sqlite3.Error) and is_full(ev):
                raise full_error(self.path) from ev
            return
        try:
            self.conn.execute("COMMIT")
        except sqlite3.OperationalError as err:
            rollback(self.conn)
            if is_busy(err):
                raise locked_error(self.path) from err
            if is_full(err):
                raise full_error(self.path) from err
            raise


def rollback(conn: sqlite3.Connection) -> None:
    """Roll back `conn`'s transaction after an error, leaving that error to say why.
    SQLite rolls the whole transaction back itself after some errors (SQLITE_FULL,
    SQLITE_IOERR, SQLITE_NOMEM ...): a second ROLLBACK then raises "no transaction is
    active", which would replace it. So only an open one is rolled back (after a failed
    COMMIT it is still open, and the next BEGIN would fail for ever), and a rollback that
    fails is not raised either. The job store (robotd.jobs) uses it too."""
    if conn.in_transaction:
        with contextlib.suppress(sqlite3.Error):
            conn.execute("ROLLBACK")
