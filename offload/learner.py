"""The worker's learn thread: stores finished learn sweeps off the serving loop.

A learn's `end` (prune, measure headings, the look-alike check, the SQLite write, the
search graph extended) takes seconds for a long sweep; on the serving thread it held up
every other robot's frames. `Learner` runs those jobs one at a time, in the order they
were submitted, on a thread of its own holding its own database connection (the
database's one writer in this process; SQLite connections belong to their thread). The
serving loop collects the outcomes with `done()` and answers the robots itself, so the
job never touches a socket or the state the loop reads.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from typing import Any, Generic, TypeVar

import structlog

log = structlog.get_logger("offload.worker")

J = TypeVar("J")  # a job, as the worker describes it
_STOP = object()


class Learner(Generic[J]):
    """One thread running `run(db, job)` for each submitted job, in order.

    `open_db()` is called on the thread (its connection is the thread's own) and the
    result closed there at the end. `run` must not raise: its return value, the outcome,
    is handed back by `done()`. `busy` is true from `submit` until `done()` returned the
    job's outcome."""

    def __init__(self, open_db: Callable[[], Any], run: Callable[[Any, J], Any]) -> None:
        self._open_db, self._run = open_db, run
        self._jobs: queue.Queue[Any] = queue.Queue()
        self._done: queue.Queue[tuple[J, Any]] = queue.Queue()
        self._pending = 0  # submitted, outcome not collected yet (loop thread only)
        self._opened = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._loop, name="learner", daemon=True)
        self._thread.start()
        self._opened.wait()
        if self._error is not None:
            raise self._error

    @property
    def busy(self) -> bool:
        return self._pending > 0

    def submit(self, job: J) -> None:
        self._pending += 1
        self._jobs.put(job)

    def done(self) -> list[tuple[J, Any]]:
        """The (job, outcome) pairs finished since the last call; never blocks."""
        out = []
        while True:
            try:
                out.append(self._done.get_nowait())
            except queue.Empty:
                break
        self._pending -= len(out)
        return out

    def stop(
        self, timeout_s: float, tick: Callable[[], None] | None = None, tick_s: float = 1.0
    ) -> tuple[list[tuple[J, Any]], list[J]]:
        """Stop the thread: the job in progress runs to its end (for up to `timeout_s`;
        its write is one transaction, so a job cut off leaves nothing half-written), the
        jobs not started are abandoned. `tick`, where given, is called every `tick_s`
        while it waits (a pool worker's heartbeat: its broker would drop it mid-store and
        send its robot elsewhere). Returns (finished, abandoned) jobs."""
        abandoned = []
        while True:
            try:
                job = self._jobs.get_nowait()
            except queue.Empty:
                break
            if job is not _STOP:
                abandoned.append(job)
        self._jobs.put(_STOP)
        until = time.monotonic() + timeout_s
        while self._thread.is_alive() and (left := until - time.monotonic()) > 0:
            self._thread.join(min(left, tick_s) if tick is not None else left)
            if tick is not None and self._thread.is_alive():
                tick()
        if self._thread.is_alive():
            log.error("learn_abandoned", waited_s=timeout_s)
        self._pending -= len(abandoned)
        return self.done(), abandoned

    def _loop(self) -> None:
        try:
            db = self._open_db()
        except BaseException as err:  # raised in the constructor, on the caller's thread
            self._error = err
            self._opened.set()
            return
        self._opened.set()
        try:
            while (job := self._jobs.get()) is not _STOP:
                self._done.put((job, self._run(db, job)))
        finally:
            db.close()
