"""A keypoint database file opened as this program reads it, the base of
vision.database.KeypointDB: the connection made (read-only where the file or its folder
cannot be written, or where asked), ours told from another program's file before anything
is written into it, the schema migrated, a copy of the file as it was kept first (or an
older one read as it is, through views), the transactions every write runs in (refused by
name where the file is read-only), and SQLite's integrity check of the whole file."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path
from types import TracebackType
from typing import Self

from robotd.errors import DatabaseError, DiskFullError
from vision.db_file import (
    BUSY_TIMEOUT_S,
    NEARLY_FULL_BYTES,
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
    writable,
)
from vision.schema import MIGRATIONS, SCHEMA_VERSION, backup_path, newer, read_as_current


class OpenDB:
    """The file opened and migrated; what it raises, vision.database.KeypointDB says. A
    context manager; `close()` is safe to call twice."""

    def __init__(self, path: str | Path, *, create: bool = True, read_only: bool = False) -> None:
        """Open (or, with `create`, make) the file and migrate it to this program's schema,
        `migrated` then saying from which version to which and `kept` where the copy of
        the file as it was is (`_keep_copy`; `kept_found`: it was there already). Raises
        DiskFullError, the file left as it was, where the disk has no room for that copy.
        With `read_only` (a command
        that only reads) it is never written: a file of an older schema is read as it is
        (vision.schema.read_as_current), so the older program can still open it."""
        self.path = Path(path)
        check_path(self.path, create)
        mounted_ro = not writable(self.path)  # a read-only mount, file or folder
        self.read_only = read_only or mounted_ro
        self._asked_read_only = read_only
        self.migrated: tuple[int, int] | None = None
        self.kept: Path | None = None
        self.kept_found = False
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

    def _migrate(self) -> None:
        # 0: a new file, made rather than upgraded (nothing older held it): nothing to say
        first = version = self._conn.execute("PRAGMA user_version").fetchone()[0]
        stepped = False
        while version < SCHEMA_VERSION:
            with self._tx():
                # read again under the write lock: another process opening the file at the
                # same moment (two workers started together on a new database) may have
                # migrated it since, and the same migration again would fail on its tables
                version = self._conn.execute("PRAGMA user_version").fetchone()[0]
                if version >= SCHEMA_VERSION:
                    break
                if version > 0 and not stepped:
                    # under the write lock, so the copy is the file as the older program
                    # left it, not one another process is migrating meanwhile
                    self._keep_copy(version)
                stepped = True
                for stmt in MIGRATIONS[version].split(";"):
                    if stmt.strip():
                        self._conn.execute(stmt)
                self._conn.execute(f"PRAGMA user_version = {version + 1}")
            if first > 0:
                start = version if self.migrated is None else self.migrated[0]
                self.migrated = (start, version + 1)
            version += 1

    def _keep_copy(self, version: int) -> None:
        """Before the first migration step of a file of schema `version`, copy it whole as
        it stands (SQLite's online backup, its write-ahead log in it, read by a second
        connection: this one holds the write lock, which SQLite's backup refuses to read
        through) to `backup_path`, the file an offload of that schema opens: a lab that
        upgraded without a backup can still roll back. One there already is kept, not
        overwritten (`kept_found`). A disk without room for it: DiskFullError naming the
        space needed, before anything is migrated."""
        out = backup_path(self.path, version)
        self.kept = out
        if out.exists():
            self.kept_found = True
            return
        pages, size = (
            self._conn.execute(f"PRAGMA {name}").fetchone()[0]
            for name in ("page_count", "page_size")
        )
        needed = pages * size + NEARLY_FULL_BYTES  # the copy, and the migration's few pages
        free = shutil.disk_usage(self.path.parent).free
        if free < needed:
            raise self._no_room(version, out, needed, free)
        reader = sqlite3.connect(self.path.resolve().as_uri() + "?mode=ro", uri=True)
        try:
            backup(reader, out)
        except FileExistsError:  # an older program's copy, made meanwhile: kept
            self.kept_found = True
        except (sqlite3.Error, OSError) as err:
            if is_full(err):
                raise self._no_room(version, out, needed, free) from err
            raise DatabaseError(
                f"{self.path}: not upgraded from schema {version} to {SCHEMA_VERSION}: the"
                f" copy of it as it was, {out}, could not be written ({err}); the file is as"
                " it was"
            ) from err
        finally:
            reader.close()

    def _no_room(self, version: int, out: Path, needed: int, free: int) -> DiskFullError:
        return DiskFullError(
            f"{self.path}: not upgraded from schema {version} to {SCHEMA_VERSION}: the copy of"
            f" it as it was, {out}, kept before a migration, needs {needed / 1e6:.1f} MB and"
            f" the disk holding it has {free / 1e6:.1f} MB free (df {self.path.parent}); free"
            f" space and start again (the file is as it was: an offload of schema {version}"
            " still opens it)"
        )

    def check_writable(self) -> bool:
        """Whether the file can be written here now (two access() calls). One opened
        read-only because it could not be (a read-only mount or folder; not `read_only`
        asked for) that now can is opened again read-write in place, on the calling thread:
        a worker whose folder was made writable stores its next learn without a restart.
        Raises as the constructor."""
        if self.read_only and not self._asked_read_only and writable(self.path):
            again = OpenDB(self.path, create=False)
            self.close()
            self._conn, self.read_only, self.migrated = again._conn, False, again.migrated
            self.kept, self.kept_found = again.kept, again.kept_found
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

    def schema_version(self) -> int:
        """The file's own schema version (PRAGMA user_version), older than SCHEMA_VERSION
        where it was opened `read_only` and not migrated."""
        return int(self._conn.execute("PRAGMA user_version").fetchone()[0])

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

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None  # type: ignore[assignment]

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
