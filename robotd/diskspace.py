"""What robotd says of, and checks in, the folders it writes: a full disk and a folder it
may not write.

A full disk clears by itself once someone frees space, so robotd goes on (robotd.held)
and, where it must exit (a job store it cannot even open), exits 1 for systemd to start it
again; its words never say to move the queue aside. A folder or file robotd may not write
needs a human, so start-up exits 2 (RestartPreventExitStatus), naming the folder or file
and the user robotd runs as. Whether an error is a full disk is vision.db_file.is_full's
rule, the keypoint database's too (given the folder, it also asks the file system: SQLite
says some writes a full disk refused as disk I/O errors).
"""

from __future__ import annotations

import errno
import os
import pwd
import sqlite3
from pathlib import Path

from robotd.errors import ConfigError
from vision.db_file import file_system, free_bytes

# Room a held job waits for before it resumes: a few frames' worth (a 640x480 JPEG is
# 30-60 kB), so that it does not turn one step, fill the disk again and be held again.
ROOM_BYTES = 1 << 20
_PERMISSION_ERRNOS = (errno.EACCES, errno.EPERM, errno.EROFS)
# Room a cancel needs where the job store's WAL must grow for it: it writes 2-4 pages of
# 4 kB (the job's row, the state index), each a WAL frame; 16 pages leave a margin.
CANCEL_ROOM_BYTES = 64 << 10


def user_name() -> str:
    """The name of the user robotd runs as (its uid where it has none)."""
    uid = os.geteuid()
    try:
        return pwd.getpwuid(uid).pw_name
    except KeyError:
        return str(uid)


def user() -> str:
    """The user robotd runs as, for messages: `robotd (uid 998)`."""
    return f"{user_name()} (uid {os.geteuid()})"


def has_room(*paths: Path) -> bool:
    """Whether every file system holding `paths` (or their nearest existing parents) has
    ROOM_BYTES free and an inode left; one that cannot be asked is not held against it.
    One os.statvfs a path."""
    for p in paths:
        st = file_system(p)
        if st is None:
            continue
        if st.f_bavail * st.f_frsize < ROOM_BYTES:
            return False
        if st.f_files and st.f_favail == 0:  # 0 f_files: the fs does not count inodes
            return False
    return True


def is_read_only(err: BaseException) -> bool:
    """Whether `err` is SQLite refusing to write a file it may only read (SQLITE_READONLY,
    or SQLITE_CANTOPEN/SQLITE_PERM for a file or folder without write permission)."""
    if not isinstance(err, sqlite3.Error):
        return False
    code = getattr(err, "sqlite_errorcode", 0) & 0xFF
    return code in (sqlite3.SQLITE_READONLY, sqlite3.SQLITE_PERM, sqlite3.SQLITE_CANTOPEN)


def full_message(path: Path, what: str) -> str:
    """`what` failed because the disk holding `path` is full: what to do, and that robotd
    resumes by itself."""
    folder = path if path.is_dir() else path.parent
    free = free_bytes(folder)
    left = f", {free // 1024} kB free" if free is not None else ""
    return (
        f"the disk holding {folder} is full{left} ({what}): free space on it (`df -h "
        f"{folder}` shows it); robotd resumes by itself once there is room, and no queued "
        "job or spooled frame is lost"
    )


def cancel_refused(job_id: int, state: str, db: Path, what: str) -> str:
    """The job store `db` on a full disk could not take the cancel of job `job_id` (still
    `state`): that it is not cancelled, what to free, and the way that needs no room."""
    folder = db.parent
    free = free_bytes(folder)
    left = f", {free // 1024} kB free" if free is not None else ""
    return (
        f"job {job_id} is not cancelled, it is still {state}: the disk holding {folder} is "
        f"full{left} ({what}): free at least {CANCEL_ROOM_BYTES // 1024} kB on it (`df -h "
        f"{folder}` shows it), then cancel it again; `robotctl stop` cancels it, and every "
        "other waiting job, whatever the disk"
    )


def read_only_message(db: Path, what: str) -> str:
    """The job store `db` (or a companion of it) cannot be written: which of its files,
    by whom, and how to give it back. Not "move it aside": the file is not damaged."""
    files = [db, db.with_name(db.name + "-wal"), db.with_name(db.name + "-shm")]
    names = ", ".join(str(f) for f in files)
    locked = [str(f) for f in files if f.exists() and not os.access(f, os.W_OK)]
    if not os.access(db.parent, os.W_OK):
        locked.append(f"the folder {db.parent}")
    which = f" ({', '.join(locked)} not writable to it)" if locked else ""
    return (
        f"cannot write the job store {db} ({what}): a permission problem, not a damaged "
        f"file: robotd runs as {user()}, which must be able to write {names}{which} and "
        f"their folder (SQLite gives -wal and -shm the mode of the file: fix all three, "
        f"e.g. `chown {user_name()}: {db}*` and `chmod 0640 {db}*`), then start robotd again"
    )


def check_writable(key: str, folder: Path) -> None:
    """Make and remove a probe file in `folder`. Raises ConfigError (exit 2) naming the
    setting, the folder and the user where robotd may not write there (permission, a
    read-only file system); any other OSError (a full disk, which clears by itself) as
    it is, for the caller to say."""
    probe = folder / f".robotd-write-probe-{os.getpid()}"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as err:
        if err.errno not in _PERMISSION_ERRNOS:
            raise
        raise ConfigError(not_writable(key, folder, err)) from err
    os.close(fd)
    probe.unlink()


def not_writable(key: str, folder: Path, err: OSError) -> str:
    """`key`'s folder cannot be written by robotd's user: what to do."""
    if err.errno == errno.EROFS:
        fix = (
            "it is on a read-only file system (under systemd: add ReadWritePaths= for it "
            "with `systemctl edit robotd`)"
        )
    else:
        fix = f"give that user write permission on it (e.g. `chown -R {user_name()}: {folder}`)"
    return (
        f"{key}: robotd, running as {user()}, cannot write in {folder} ({err.strerror}): "
        f"{fix}, then start robotd again"
    )
