"""One robotd per state directory: an exclusive lock held for the process's life.

Two robotd on one state_dir would both recover the job a crash left running and turn two
bases (or one twice) for it, and each would take the control socket from the other. The
lock (``fcntl.flock`` on ``<state_dir>/robotd.lock``, holding the holder's pid) is taken
before the job store is recovered or the socket touched; the kernel drops it when the
process ends, however it ends, so a crash leaves no stale lock behind.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
from pathlib import Path

from robotd.diskspace import full_message, not_writable
from robotd.errors import ConfigError, DiskFullError, RobotdError
from vision.db_file import is_full

LOCK_NAME = "robotd.lock"


class StateDirLocked(RobotdError, RuntimeError):
    """Another live process holds the state directory's lock."""


class StateLock:
    """The lock on `state_dir`: `acquire()` takes it or raises StateDirLocked naming the
    holder's pid; `release()` (safe to call twice) gives it up."""

    def __init__(self, state_dir: Path) -> None:
        self.path = Path(state_dir) / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> None:
        """Take the lock and write this process's pid into the lock file. Raises
        StateDirLocked when another process holds it, ConfigError (exit 2) when robotd may
        not write state_dir, DiskFullError (exit 1) on a full disk."""
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o640)
        except OSError as err:
            if err.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
                # a human must fix it: exit 2, not systemd trying again every RestartSec
                raise ConfigError(
                    not_writable("state_dir", self.path.parent, err)
                    + f" (robotd could not open its lock file {self.path})"
                ) from err
            if is_full(err):
                raise DiskFullError(
                    full_message(self.path, f"cannot make {self.path}: {err}")
                ) from err
            raise RobotdError(f"state_dir: cannot open the lock file {self.path}: {err}") from err
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_pid(fd)
            os.close(fd)
            raise StateDirLocked(
                f"another robotd (pid {holder}) is running on state_dir "
                f"{self.path.parent} (it holds {self.path}): one robotd per state_dir"
            ) from None
        # The pid is for the message a second robotd gives; the lock is the flock. A full
        # disk may refuse the few bytes, and robotd must not exit for that.
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)  # closing drops the flock; the file stays (no unlink race)

    def __enter__(self) -> StateLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _read_pid(fd: int) -> str:
    try:
        text = os.pread(fd, 32, 0).decode(errors="replace").strip()
    except OSError:
        text = ""
    return text if text.isdigit() else "unknown"
