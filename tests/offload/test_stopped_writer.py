"""A pool worker stopped (SIGSTOP) while it holds the shared database's write lock, in the
middle of storing robot 1's learn (tests/offload/lock_holding_worker.py), and robot 2's
learn ending on the other worker meanwhile: the other worker answers `busy`, naming the
locked file, after its 5 s wait, and serves on; robot 2's client sends the end again; once
the stopped worker is killed (the kernel releases its lock, its transaction never
committed) or woken (it commits), each visit is stored exactly once and the file is
sound. Real processes: the broker in a thread, both workers and their SQLite locks in
processes of their own."""

from __future__ import annotations

import contextlib
import signal
import sqlite3
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from offload import keys
from offload.client import OffloadClient
from robotd.errors import WorkerBusyError
from tests.offload.conftest import H, W, free_port, kill, render, spawn, wait_log
from tests.offload.test_multi_failover import broker, client, teach_bedroom, wait_members
from tests.offload.test_multi_robots import visit_rows

pytestmark = pytest.mark.timeout(150)
ONCE_EACH = [("bedroom", "A"), ("kitchen", "A"), ("living", "A"), ("office", "A")]


@pytest.fixture
def key_dir(tmp_path: Path) -> Path:
    """Keys for the workers (and pool) and two robots."""
    keys.init_keys(tmp_path / "keys", ("r1", "r2"))
    return tmp_path / "keys"


class Ending:
    """`client.end_sweep(sweep_id)` on a thread of its own (a client is one thread's: this
    one's only), so the test goes on while it waits; `wait` gives its final or error."""

    def __init__(self, c: OffloadClient, sweep_id: str) -> None:
        self.final: Any = None
        self.error: Exception | None = None
        self._thread = threading.Thread(target=self._run, args=(c, sweep_id), daemon=True)
        self._thread.start()

    def _run(self, c: OffloadClient, sweep_id: str) -> None:
        try:
            self.final = c.end_sweep(sweep_id, timeout_s=60.0)
        except Exception as err:  # handed to the test
            self.error = err

    def wait(self, timeout_s: float = 90.0) -> Ending:
        self._thread.join(timeout_s)
        assert not self._thread.is_alive(), "end_sweep did not return"
        return self


@dataclass
class Stopped:
    """The pool as the tests take it: the stopped writer, robot 1's end waiting, robot 2's
    learn of living/A sent (all frames answered, its end not yet)."""

    victim: Any
    survivor_log: Path
    r1_end: Ending
    c2: OffloadClient


@contextlib.contextmanager
def stopped_writer(db: Path, key_dir: Path, tmp: Path, r2_retries: int) -> Iterator[Stopped]:
    """A CURVE broker (heartbeats 0.2 s, dropped after 5 missed) with the lock-holding
    worker, which takes robot 1's learn of bedroom/A, then a real `offload serve
    --connect`; robot 1's end stops the first holding the write lock, and robot 2 (with
    `r2_retries`) sends its learn to the pool: to the other worker."""
    front, back = free_port(), free_port()
    backend = f"tcp://127.0.0.1:{back}"
    procs: list[Any] = []
    with broker(key_dir, front, back) as b:
        try:
            args = [str(db), backend, str(key_dir)]
            victim_log = tmp / "victim.log"
            procs.append(spawn(args, victim_log, "tests.offload.lock_holding_worker"))
            wait_members(b, 1)
            ep = f"tcp://127.0.0.1:{front}"
            with (
                client(ep, key_dir, "r1", tmp / "s1", timeout_s=5.0, retries=10) as c1,
                client(ep, key_dir, "r2", tmp / "s2", timeout_s=5.0, retries=r2_retries) as c2,
            ):
                teach_bedroom(c1, procs)  # on the only worker: the victim
                survivor_log = tmp / "survivor.log"
                serve = ["serve", "--db", str(db), "--connect", backend]
                serve += ["--keys", str(key_dir), "--heartbeat-s", "0.2"]
                procs.append(spawn(serve, survivor_log))
                wait_members(b, 2)
                r1_end = Ending(c1, "learn1")
                assert wait_log(victim_log, "holding_write_lock", 30), "the victim never stopped"
                frames = render("living_A", [float(h) for h in range(0, 360, 10)])
                c2.start_sweep("learn2", "learn", place="living", visit="A")
                for seq, (h, jpeg) in enumerate(frames):
                    c2.send_frame("learn2", seq, h, None, jpeg, W, H)
                assert c2.decision_for("learn2", len(frames) - 1, 30) is not None
                try:
                    yield Stopped(procs[0], survivor_log, r1_end, c2)
                finally:
                    kill(procs[0])  # a victim still stopped lets robot 1's end return
                    r1_end.wait()
        finally:
            for p in procs:
                kill(p)


def stored(end: Ending | Any) -> tuple[str | None, bool] | str:
    """A learn's final as (place, already_stored), or the error its end_sweep raised."""
    final = end.final if isinstance(end, Ending) else end
    if final is None or final.visit is None:
        return repr(end.error) if isinstance(end, Ending) else "no visit"
    return final.visit["place"], bool(final.visit.get("already_stored", False))


def integrity(db: Path) -> str:
    with contextlib.closing(sqlite3.connect(db)) as conn:
        return str(conn.execute("PRAGMA integrity_check").fetchone()[0])


def test_a_writer_stopped_then_killed(db_copy: Path, tmp_path: Path, key_dir: Path) -> None:
    """Robot 2's end meets the lock: `busy` twice (its client sends the end once again),
    then WorkerBusyError naming the file, its sweep kept; the stopped writer killed, the
    same end_sweep is stored at once, and robot 1's learn, replayed on the other worker,
    once (the killed writer's transaction gone)."""
    with stopped_writer(db_copy, key_dir, tmp_path, r2_retries=1) as s:
        t0 = time.monotonic()
        with pytest.raises(WorkerBusyError) as refused:
            s.c2.end_sweep("learn2", timeout_s=60.0)
        busy_s = time.monotonic() - t0
        kill(s.victim)
        t_kill = time.monotonic()
        final2 = s.c2.end_sweep("learn2", timeout_s=60.0)
        after_kill_s = time.monotonic() - t_kill
        r1 = s.r1_end.wait()
    said = str(refused.value)
    assert (True, True, True, ("living", False), ("bedroom", False), ONCE_EACH, "ok") == (
        f"{db_copy} is locked by another process" in said and "2 times in a row" in said,
        5.0 < busy_s < 40.0,  # each busy after the 5 s wait: waited, not hung
        after_kill_s < 5.0,
        stored(final2),
        stored(r1),
        visit_rows(db_copy),
        integrity(db_copy),
    )


def test_a_writer_stopped_then_woken(db_copy: Path, tmp_path: Path, key_dir: Path) -> None:
    """Robot 2's end meets the lock, `busy`, sent again by its client; the stopped writer
    woken commits robot 1's learn, robot 2's is stored next, and robot 1 is answered (by
    the woken writer, or by its replay on the other worker finding the visit stored,
    `already_stored`): each visit once."""
    with stopped_writer(db_copy, key_dir, tmp_path, r2_retries=3) as s:
        r2 = Ending(s.c2, "learn2")
        busy = wait_log(s.survivor_log, '"event": "busy"', 30)
        s.victim.send_signal(signal.SIGCONT)
        r2.wait()
        r1 = s.r1_end.wait()
    assert (True, ("living", False), "bedroom", ONCE_EACH, "ok") == (
        busy,
        stored(r2),
        stored(r1)[0],  # the woken writer's own final, or the replay's `already_stored`
        visit_rows(db_copy),
        integrity(db_copy),
    )
