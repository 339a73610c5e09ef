"""vision.db_file.is_full, the one rule for a full disk (the keypoint database's, offload's
and robotd's), on the errors a real full disk gives: a 1 MB tmpfs filled by a file (root,
where mounting is allowed; skipped otherwise)."""

from __future__ import annotations

import os
import sqlite3
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from offload.spool import Spool
from robotd.errors import DatabaseError, DiskFullError, OffloadError
from tests.tmpfs import mounted_tmpfs
from vision.db_file import full_error, is_full

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def disk(tmp_path: Path) -> Iterator[Path]:
    """A 1 MB tmpfs holding `wal.sqlite` (a WAL database, its -wal and -shm removed) and
    then a file filling it to the last block."""
    with mounted_tmpfs(tmp_path / "tmpfs", "size=1m") as mnt:
        conn = sqlite3.connect(mnt / "wal.sqlite")
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("CREATE TABLE t (x BLOB)")
        conn.close()  # the last connection: -wal checkpointed and removed, -shm kept
        (mnt / "wal.sqlite-shm").unlink(missing_ok=True)
        fd = os.open(mnt / "fill", os.O_WRONLY | os.O_CREAT, 0o600)
        try:
            with pytest.raises(OSError):  # ENOSPC: full, as meant
                while True:
                    os.write(fd, b"x" * 4096)
        finally:
            os.close(fd)
        yield mnt


def _raised(make: object) -> BaseException:
    """What calling `make` raised."""
    with pytest.raises(BaseException) as got:
        make()  # type: ignore[operator]
    return got.value


def test_a_frame_the_spool_cannot_write_is_a_full_disk(disk: Path) -> None:
    """The spool's OffloadError for a frame on a full disk (raised from ENOSPC) is full,
    which the keypoint database's rule missed."""
    err = _raised(lambda: Spool(disk / "spool").open_sweep(uuid.uuid4().hex, "learn", "a", "A"))
    assert (OffloadError, True) == (type(err), is_full(err)), err


def test_a_wal_file_whose_shm_cannot_grow_is_full_without_its_folder(disk: Path) -> None:
    """A WAL database opened on a full disk (its -shm not grown: SQLITE_IOERR_SHMSIZE) is
    full even where the folder is not given, which robotd's rule needed, and so is the job
    store's DiskFullError raised from it."""
    conn = sqlite3.connect(disk / "wal.sqlite")
    err = _raised(lambda: conn.execute("SELECT count(*) FROM t").fetchone())
    said = _raised(_raise_from(DiskFullError("the disk holding it is full"), err))
    assert ("SQLITE_IOERR_SHMSIZE", True, True) == (
        getattr(err, "sqlite_errorname", None),
        is_full(err),
        is_full(said),
    ), err


def test_a_full_keypoint_write_said_again_by_its_caller_is_still_full(disk: Path) -> None:
    """SQLITE_FULL from a write on a full disk, as `full_error`, and that error raised from
    again by a caller (two deep, which the keypoint database's rule missed), are full."""
    conn = sqlite3.connect(disk / "rollback.sqlite")
    err = _raised(lambda: conn.execute("CREATE TABLE t (x)"))
    refused = _raised(_raise_from(full_error(disk / "rollback.sqlite"), err))
    again = _raised(_raise_from(DatabaseError("cannot store the learn"), refused))
    assert ("SQLITE_FULL", True, True, True) == (
        getattr(err, "sqlite_errorname", None),
        is_full(err),
        is_full(refused),
        is_full(again),
    ), err


def test_an_error_raised_from_none_over_a_full_disk_is_not_full(disk: Path) -> None:
    """An error raised `from None` while handling a full disk says the disk was not why."""
    fd = os.open(disk / "fill", os.O_WRONLY | os.O_APPEND)
    try:
        err = _raised(lambda: os.write(fd, b"x" * 4096))
    finally:
        os.close(fd)

    def handled() -> None:
        try:
            raise err
        except OSError:
            raise ValueError("not the disk's fault") from None

    assert (True, False) == (is_full(err), is_full(_raised(handled)))


def test_another_sqlite_error_on_a_full_disk_is_not_full(disk: Path) -> None:
    """A statement SQLite refuses for itself (no such table) on a full disk, the folder
    given, is not a full disk."""
    conn = sqlite3.connect(disk / "rollback.sqlite")
    err = _raised(lambda: conn.execute("SELECT * FROM missing"))
    assert (sqlite3.OperationalError, False) == (type(err), is_full(err, disk)), err


def _raise_from(outer: BaseException, inner: BaseException) -> object:
    """A callable raising `outer` from `inner`, as the callers of the rule do."""

    def go() -> None:
        raise outer from inner

    return go
