"""A real pool worker process (`offload serve --connect` minus the CLI) that SIGSTOPs itself
in the middle of storing its first learn: its visit's rows written inside the write
transaction, before COMMIT, so it stops holding the database's write lock, as a worker
suspended or swapped out at that moment would. `python -m tests.offload.lock_holding_worker
DB CONNECT KEYS`; it logs `holding_write_lock` just before it stops. The test then kills
it (the kernel releases its locks, the transaction never committed) or wakes it (SIGCONT:
it commits and serves on)."""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path
from typing import Any

import structlog

from offload.logs import configure_logging
from offload.pool_worker import serve_connect
from offload.worker import Worker
from vision.database import KeypointDB

_insert_visit = KeypointDB._insert_visit
_stopped = False


def _insert_then_stop(self: KeypointDB, *args: Any, **kw: Any) -> Any:
    """The learn's rows inserted, its transaction open: stop the whole process, once."""
    global _stopped
    info = _insert_visit(self, *args, **kw)
    if not _stopped:
        _stopped = True
        structlog.get_logger("tests.offload").warning("holding_write_lock")  # the test waits
        os.kill(os.getpid(), signal.SIGSTOP)
    return info


def main() -> None:
    db, connect, keys_dir = sys.argv[1:4]
    configure_logging("info", json=True, stream=sys.stdout)
    KeypointDB._insert_visit = _insert_then_stop  # type: ignore[method-assign]
    worker = Worker(Path(db), name=f"stopping-{os.getpid()}")
    try:
        serve_connect(worker, connect, Path(keys_dir), heartbeat_s=0.2)
    finally:
        worker.close()


if __name__ == "__main__":
    main()
