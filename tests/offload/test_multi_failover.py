"""Several robots on a CURVE pool of two real worker processes: a worker SIGKILLed while
it stores a learn or in the middle of a localise sweep, and the pool broker restarted
mid-sweep. robotd's client replays from its spool on the other worker; the visit is
stored exactly once. A lost worker's robots are told by the broker: their clients here
have no retry (`retries=0`), so waiting out a timeout would fail the test."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from offload import keys
from offload.client import OffloadClient
from offload.pool import Broker
from tests.offload.conftest import (
    H,
    W,
    broker_thread,
    free_port,
    kill,
    members_after,
    render,
    same_decision,
    spawn,
)
from tests.offload.test_multi_robots import HEADINGS, visit_rows


@pytest.fixture
def key_dir(tmp_path: Path) -> Path:
    """Keys for the worker (and pool) and two robots."""
    keys.init_keys(tmp_path / "keys", ("r1", "r2"))
    return tmp_path / "keys"


@contextlib.contextmanager
def broker(key_dir: Path, front: int, back: int) -> Iterator[Broker]:
    """A CURVE pool broker in a thread on fixed ports (so it can be restarted on them)."""
    with broker_thread(
        key_dir, f"tcp://127.0.0.1:{front}", f"tcp://127.0.0.1:{back}", liveness=5
    ) as (b, _, _):
        yield b


def wait_members(b: Broker, n: int, timeout_s: float = 30.0) -> None:
    assert n == members_after(b, n, timeout_s), "workers did not join"


def client(
    ep: str, key_dir: Path, name: str, spool: Path, timeout_s: float = 1.0, retries: int = 10
) -> OffloadClient:
    return OffloadClient(
        [ep],
        spool,
        server_public_key=key_dir / "worker.key",
        client_keys=key_dir / f"{name}.key_secret",
        timeout_s=timeout_s,
        retries=retries,
    )


def pool_of_two(db: Path, key_dir: Path, back: int, logs: Path) -> list:
    """Two `offload serve --connect` processes on the broker's backend port."""
    args = ["serve", "--db", str(db), "--connect", f"tcp://127.0.0.1:{back}"]
    args += ["--keys", str(key_dir), "--heartbeat-s", "0.2"]
    return [spawn(args, logs / f"w{i}.log") for i in (1, 2)]


@contextlib.contextmanager
def joined_pool(db: Path, key_dir: Path, logs: Path) -> Iterator[tuple[str, list]]:
    """A CURVE broker with two worker processes joined; yields its frontend and the
    processes (killed on the way out)."""
    front, back = free_port(), free_port()
    procs: list = []
    with broker(key_dir, front, back) as b:
        try:
            procs += pool_of_two(db, key_dir, back, logs)
            wait_members(b, 2)
            yield f"tcp://127.0.0.1:{front}", procs
        finally:
            for p in procs:
                kill(p)


def _pid(worker: str) -> int:
    return int(worker.rsplit("-", 1)[1])


def teach_bedroom(c: OffloadClient, procs: list) -> tuple[Any, Any]:
    """Send a 36-frame learn of bedroom/A as sweep `learn1` (its end not yet); returns the
    last frame's ack and the worker process holding the sweep. 36 frames: its end (pruning,
    headings, the look-alike check) takes well over 0.05 s even on a fast machine."""
    frames = render("bedroom_A", [float(h) for h in range(0, 360, 10)])
    c.start_sweep("learn1", "learn", place="bedroom", visit="A")
    for seq, (h, jpeg) in enumerate(frames):
        c.send_frame("learn1", seq, h, None, jpeg, W, H)
    ack = c.decision_for("learn1", len(frames) - 1, 30)
    assert ack is not None
    return ack, next(p for p in procs if p.pid == _pid(ack.worker))


def test_a_worker_killed_while_it_stores_a_learn(
    db_copy: Path, tmp_path: Path, key_dir: Path, query_frames: list, oracle: list
) -> None:
    """Robot 1's learn worker SIGKILLed mid-end, robot 2 localising on the pool: the learn
    is replayed on the survivor and stored once, the localise answers unchanged. Robot 1
    has no retry and a 30 s end timeout: the broker's word that its worker is lost starts
    the replay (before it, the robot waited out the end's timeout, a minute in robotd)."""
    with (
        joined_pool(db_copy, key_dir, tmp_path) as (ep, procs),
        client(ep, key_dir, "r1", tmp_path / "s1", timeout_s=30.0, retries=0) as c1,
        client(ep, key_dir, "r2", tmp_path / "s2") as c2,
    ):
        ack, victim = teach_bedroom(c1, procs)
        c2.start_sweep("q", "localise")
        for seq, (h, jpeg) in enumerate(query_frames):
            c2.send_frame("q", seq, h, None, jpeg, W, H)
        # the learn's end is stored on its worker's learn thread; kill it meanwhile
        killer = threading.Timer(0.05, kill, (victim,))
        killer.start()
        final = c1.end_sweep("learn1", timeout_s=30.0)
        killer.join()
        got = [c2.decision_for("q", i, 30) for i in range(len(query_frames))]
        q = c2.end_sweep("q", timeout_s=10.0)
    dumps = [a.model_dump() for a in got if a is not None] + [q.decision.model_dump()]  # type: ignore[union-attr]
    assert (
        True,
        [True] * len(oracle),
        [("bedroom", "A"), ("kitchen", "A"), ("office", "A")],
    ) == (
        final.worker != ack.worker,
        [same_decision(a, d) for a, d in zip(oracle, dumps, strict=True)],
        visit_rows(db_copy),
    )


def test_a_worker_killed_mid_sweep(
    db_copy: Path, tmp_path: Path, key_dir: Path, query_frames: list, oracle: list
) -> None:
    """A localise sweep's worker SIGKILLed with frames in flight: the broker tells the
    robot (no retry, 30 s timeout), which replays on the survivor; every decision is the
    one it would have had."""
    with (
        joined_pool(db_copy, key_dir, tmp_path) as (ep, procs),
        client(ep, key_dir, "r1", tmp_path / "s1", timeout_s=30.0, retries=0) as c,
    ):
        c.start_sweep("q", "localise")
        for seq, (h, jpeg) in enumerate(query_frames[:4]):
            c.send_frame("q", seq, h, None, jpeg, W, H)
        first = [c.decision_for("q", i, 30) for i in range(4)]
        assert first[-1] is not None
        for seq, (h, jpeg) in enumerate(query_frames[4:], 4):
            c.send_frame("q", seq, h, None, jpeg, W, H)
        c.decisions(0.0)  # sent now, not when the next call waits
        kill(next(p for p in procs if p.pid == _pid(first[-1].worker)))
        rest = [c.decision_for("q", i, 30) for i in range(4, len(query_frames))]
        q = c.end_sweep("q", timeout_s=30.0)
    got = [*first, *rest]
    dumps = [a.model_dump() for a in got if a is not None] + [q.decision.model_dump()]  # type: ignore[union-attr]
    assert (True, [True] * len(oracle)) == (
        q.worker != first[-1].worker,
        [same_decision(a, d) for a, d in zip(oracle, dumps, strict=True)],
    )


def test_a_worker_stopped_while_it_stores_a_learn_answers_it(
    db_copy: Path, tmp_path: Path, key_dir: Path
) -> None:
    """SIGTERM while a learn is on the learn thread: the robot gets its own final (not a
    replay's `already_stored`) before the worker exits, and the visit is stored once."""
    import signal

    from tests.offload.conftest import robot
    from tests.offload.test_multi_robots import ask, end, kind, learn, recv

    frames = render("bedroom_A", HEADINGS)
    ep = f"tcp://127.0.0.1:{free_port()}"
    proc = spawn(
        ["serve", "--db", str(db_copy), "--bind", ep, "--keys", str(key_dir)], tmp_path / "w.log"
    )
    try:
        with robot(ep, key_dir, "r1") as r1:
            first = ask(r1, learn("s", 0, frames[0], "bedroom"), timeout_s=30)
            for seq, shot in enumerate(frames[1:], 1):
                assert "stored" == kind(ask(r1, learn("s", seq, shot, "bedroom")))
            r1.send_multipart(end("s", len(frames)))
            time.sleep(0.1)
            proc.send_signal(signal.SIGTERM)
            final = recv(r1)
        proc.wait(20)
    finally:
        kill(proc)
    assert ("stored", "final", None, 0, [("bedroom", "A"), ("kitchen", "A"), ("office", "A")]) == (
        kind(first),
        kind(final),
        final["visit"].get("already_stored"),
        proc.returncode,
        visit_rows(db_copy),
    )


def _stop_a_pool_worker_mid_learn(
    db: Path, tmp_path: Path, key_dir: Path, held_s: float = 0.0
) -> tuple[int, dict]:
    """A pool of one worker process (beats every 0.2 s; the broker drops it after 1 s of
    none) teaches bedroom A; SIGTERM 0.1 s after the end, the write lock held by this
    process for `held_s` from just before the end. Returns the broker's workers after
    `held_s` and the robot's answer to the end."""
    import signal

    from tests.offload.conftest import robot
    from tests.offload.test_learn_thread import write_locked
    from tests.offload.test_multi_robots import ask, end, kind, learn, recv

    frames = render("bedroom_A", HEADINGS)
    front, back = free_port(), free_port()
    with broker(key_dir, front, back) as b:
        args = ["serve", "--db", str(db), "--connect", f"tcp://127.0.0.1:{back}"]
        proc = spawn([*args, "--keys", str(key_dir), "--heartbeat-s", "0.2"], tmp_path / "w.log")
        try:
            wait_members(b, 1)
            with robot(f"tcp://127.0.0.1:{front}", key_dir, "r1") as r1:
                for seq, shot in enumerate(frames):
                    assert "stored" == kind(ask(r1, learn("s", seq, shot, "bedroom")))
                with write_locked(db) if held_s else contextlib.nullcontext():
                    r1.send_multipart(end("s", len(frames)))
                    time.sleep(0.1)
                    proc.send_signal(signal.SIGTERM)
                    time.sleep(held_s)
                    kept = len(b.members)
                final = recv(r1, timeout_s=20)
            proc.wait(20)
        finally:
            kill(proc)
    return kept, final


def test_a_pool_worker_stopped_while_it_stores_a_learn_answers_it(
    db_copy: Path, tmp_path: Path, key_dir: Path
) -> None:
    """The same through a pool: the stopping worker's final reaches the robot."""
    from tests.offload.test_multi_robots import kind

    _, final = _stop_a_pool_worker_mid_learn(db_copy, tmp_path, key_dir)
    assert ("final", None, [("bedroom", "A"), ("kitchen", "A"), ("office", "A")]) == (
        kind(final),
        final["visit"].get("already_stored"),
        visit_rows(db_copy),
    )


def test_a_pool_worker_stopped_beats_while_its_learn_waits_for_the_database(
    db_copy: Path, tmp_path: Path, key_dir: Path
) -> None:
    """SIGTERM while the learn thread waits 2.5 s for the write lock (another process
    holds it), longer than the broker's 1 s of missed beats: the stopping worker goes on
    beating, so the broker keeps it and the robot gets its final, not `unknown_sweep`."""
    from tests.offload.test_multi_robots import kind

    kept, final = _stop_a_pool_worker_mid_learn(db_copy, tmp_path, key_dir, held_s=2.5)
    assert (1, "final", [("bedroom", "A"), ("kitchen", "A"), ("office", "A")]) == (
        kept,
        kind(final),
        visit_rows(db_copy),
    )


def test_a_pool_restarted_mid_sweep(
    db_copy: Path, tmp_path: Path, key_dir: Path, query_frames: list, oracle: list
) -> None:
    """The broker restarted on its ports after frame 3 of a localise sweep (two workers):
    the sweep ends with the answers it would have had, and the workers rejoin."""
    front, back = free_port(), free_port()
    ep = f"tcp://127.0.0.1:{front}"
    procs = []
    try:
        with broker(key_dir, front, back) as b:
            procs = pool_of_two(db_copy, key_dir, back, tmp_path)
            wait_members(b, 2)
            c = client(ep, key_dir, "r1", tmp_path / "s1")
            c.start_sweep("q", "localise")
            for seq, (h, jpeg) in enumerate(query_frames[:4]):
                c.send_frame("q", seq, h, None, jpeg, W, H)
            first = [c.decision_for("q", i, 30) for i in range(4)]
        with c, broker(key_dir, front, back) as b:
            for seq, (h, jpeg) in enumerate(query_frames[4:], 4):
                c.send_frame("q", seq, h, None, jpeg, W, H)
            rest = [c.decision_for("q", i, 30) for i in range(4, len(query_frames))]
            q = c.end_sweep("q", timeout_s=10.0)
            wait_members(b, 2)
    finally:
        for p in procs:
            kill(p)
    dumps = [a.model_dump() for a in first + rest if a is not None] + [q.decision.model_dump()]  # type: ignore[union-attr]
    assert [True] * len(oracle) == [same_decision(a, d) for a, d in zip(oracle, dumps, strict=True)]
