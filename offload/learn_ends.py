"""An offload worker's learn ends: where each is stored, and how it is answered.

The serving loops (offload.transport, offload.pool_worker) start a learn thread
(`LearnEnds.start`, offload.learner) with its own database connection, the one that
writes; a learn's `end` is handed to it and the loop goes on answering frames, then sends
the replies `finished()` gives. Without the thread (or without a route to answer) the
learn is stored on the loop before its `end` is answered. The job (offload.learn_store)
reads the configuration and model it was handed and changes only its own sweep, which
takes no frame meanwhile; what the localise path reads (configuration, model, catalogue)
the worker swaps in whole on the loop (`apply`, given the `Loaded` a learn left).

The same thread loads the database again after another process committed to it (`reload`:
an import of sixty visits takes tens of seconds to read, which on the loop kept every
robot's frames waiting); sweeps opened meanwhile are answered from the model in use.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import structlog

from offload.learn_store import (
    LearnJob,
    LearnOutcome,
    Loaded,
    Loads,
    ReloadJob,
    is_locked,
    open_db,
    passes,
    reload_db,
    store_learn,
)
from offload.learner import Learner
from offload.protocol import Final
from offload.worker_replies import reply_for
from offload.worker_sweeps import HeldSweep
from robotd.errors import RobotdError
from vision.db_file import BUSY_TIMEOUT_S

log = structlog.get_logger("offload.worker")
# how long a learn queued behind one that found the write lock held waits for it
LOCKED_AGAIN_WAIT_S = 0.5


class LearnEnds:
    """The learn ends of the worker named `worker`, whose database is `db`; `apply` swaps
    in what the localise path reads (on the serving loop). The learn thread is started by
    `start` and stopped by `stop`; the worker's `start_learner`, `learning`, `finished`
    and `stop_learner` are these."""

    def __init__(
        self,
        worker: str,
        db: Any,
        loads: Loads,
        apply: Callable[[Loaded, tuple[int, int] | None], None],
    ) -> None:
        self.worker, self.db, self.loads, self._apply = worker, db, loads, apply
        self.learner: Learner[LearnJob | ReloadJob] | None = None
        # until when (time.monotonic()) a learn waits only briefly for the write lock: one
        # just found it held (`_store`; read and set by whichever thread stores learns)
        self._locked_until = 0.0

    def start(self) -> None:
        """Store learns on a thread of their own from now on (`end` with a route)."""
        if self.learner is None:
            path = self.db.path
            self.learner = Learner(lambda: open_db(path), self._run)

    @property
    def busy(self) -> bool:
        """Whether the learn thread holds a job (a learn, a reload) whose outcome
        `finished()` has not taken."""
        return self.learner is not None and self.learner.busy

    def reload(self, job: ReloadJob) -> bool:
        """Load the database again on the learn thread, behind the jobs it holds (their
        commits are in the load); False where there is no learn thread (the caller loads
        it itself). Its outcome is applied by `finished()`."""
        if self.learner is None:
            return False
        log.info("reload_started", reason="another process changed the database")
        self.learner.submit(job)
        return True

    def finished(self) -> list[tuple[Any, bytes]]:
        """(route, reply) for every request waiting on a learn stored since the last call;
        never raises."""
        if self.learner is None:
            return []
        return self._answer(self.learner.done())

    def stop(
        self, timeout_s: float, tick: Callable[[], None] | None, tick_s: float
    ) -> list[tuple[Any, bytes]]:
        """Stop the learn thread (`Worker.stop_learner`); the replies to send, as
        `finished`."""
        if self.learner is None:
            return []
        learner, self.learner = self.learner, None
        finished, abandoned = learner.stop(timeout_s, tick, tick_s)
        for job in abandoned:
            if isinstance(job, ReloadJob):  # the next start reads the database anyway
                continue
            job.st.ending, job.st.waiters = False, []
            log.warning(
                "learn_not_stored", sweep=job.sweep_id, robot=job.st.robot, reason="worker stopping"
            )
        return self._answer(finished)

    def end(self, job: LearnJob, route: Any) -> bytes | None:
        """A learn's `end`, its frames all held: its final where it is stored here and now
        (no learn thread, or no `route`); else None, the reply to `route` coming from
        `finished()`. A repeated end of a learn being stored starts nothing again. Raises
        as `Worker.handle` answers."""
        st = job.st
        if self.learner is None or route is None:  # stored here and now
            return self._finish(job.sweep_id, st, self._store(self.db, job))
        if not st.ending:
            st.ending = True
            self.learner.submit(job)
        if route not in st.waiters:
            st.waiters.append(route)
        return None

    def _answer(self, finished: list[tuple[LearnJob | ReloadJob, Any]]) -> list[tuple[Any, bytes]]:
        out = []
        for job, outcome in finished:
            if isinstance(job, ReloadJob):
                self._reloaded(job, outcome)
                continue
            st = job.st
            # idle from its answer on, however long it queued (HeldSweeps.expire)
            st.ending, st.touched = False, time.monotonic()
            try:
                reply = self._finish(job.sweep_id, st, outcome)
            except Exception as err:
                reply = reply_for(self.worker, err, job.sweep_id, None)
            waiters, st.waiters = st.waiters, []
            out += [(route, reply) for route in waiters]
        return out

    def _finish(self, sweep_id: str, st: HeldSweep, outcome: LearnOutcome) -> bytes:
        """On the serving loop: a learn job's outcome applied (the database as it left it
        swapped in) and answered; raises as `handle` answers (a refusal kept for good; a
        database locked elsewhere or a full disk `busy`, the sweep kept for the same end
        again: offload.learn_store.passes)."""
        if outcome.error is not None:
            err = outcome.error
            if isinstance(err, RobotdError) and not passes(err):
                raise st.refuse(str(err)) from err
            raise err
        if outcome.loaded is not None:
            self._apply(outcome.loaded, None)
        assert outcome.visit is not None
        st.frames, st.features, st.held_bytes, st.prepared = [], [], 0, None
        return st.finish(
            Final(
                sweep_id=sweep_id,
                mode="learn",
                worker=self.worker,
                frame_count=st.next_seq,
                visit=outcome.visit,
            )
        )

    def _reloaded(self, job: ReloadJob, outcome: LearnOutcome) -> None:
        """On the serving loop: a reload's model swapped in, or its error logged (the model
        in use stays, and the next sweep tries again: the stamp did not move)."""
        if outcome.loaded is not None:
            self._apply(outcome.loaded, job.version)
            return
        log.error(
            "reload_failed",
            error=str(outcome.error),
            hint="sweeps are answered from the database as it was; the next sweep tries again",
        )

    def _run(self, db: Any, job: LearnJob | ReloadJob) -> LearnOutcome:
        """What the learn thread runs for a job (`Learner`'s `run`)."""
        if isinstance(job, ReloadJob):
            return reload_db(db, job, self.loads)
        return self._store(db, job)

    def _store(self, db: Any, job: LearnJob) -> LearnOutcome:
        """Store a learn in `db` (the learn thread's connection, or the loop's own without
        the thread): offload.learn_store.store_learn; never raises. Learns are stored one
        at a time, so behind a write lock another process holds, each queued learn would
        wait out the whole lock wait in turn (n learns: `busy` after 5n s, past robotd's
        end timeout from about 12): once one has, the next ones wait briefly, until one
        gets past the lock (stored, or refused for another reason) or the lock wait has
        passed since the last `busy`."""
        now = time.monotonic()
        wait_s = LOCKED_AGAIN_WAIT_S if now < self._locked_until else BUSY_TIMEOUT_S
        outcome = store_learn(db, job, self.loads, wait_s)
        locked = outcome.error is not None and is_locked(outcome.error)
        self._locked_until = time.monotonic() + BUSY_TIMEOUT_S if locked else 0.0
        return outcome
