"""Workers dying mid-sweep (SIGKILL of real processes): no frame lost, same decision."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from offload.client import OffloadClient
from offload.pool import Broker
from tests.offload.conftest import (
    H,
    W,
    free_port,
    kill,
    same_decision,
    spawn,
    wait_welcome,
)


def _pid(worker: str) -> int:
    return int(worker.rsplit("-", 1)[1])


def _run_sweep_killing(c: OffloadClient, frames: list, kill_after: int, on_kill) -> tuple:  # type: ignore[no-untyped-def]
    """Send a localise sweep; after frame `kill_after` is answered call on_kill(worker).

    Returns (every decision and the final as dicts, the worker that gave the final)."""
    c.start_sweep("s", "localise")
    answers = []
    for seq, (h, jpeg) in enumerate(frames):
        c.send_frame("s", seq, h, None, jpeg, W, H)
        if seq == kill_after:
            d = c.decision_for("s", seq, 30)
            assert d is not None
            on_kill(d.worker)
    answers = [c.decision_for("s", i, 30) for i in range(len(frames))]
    final = c.end_sweep("s", timeout_s=30)
    dumps = [a.model_dump() for a in answers] + [final.decision.model_dump()]  # type: ignore[union-attr]
    return dumps, final.worker


def test_worker_restarted_mid_sweep(
    db_copy: Path, tmp_path: Path, query_frames: list, oracle: list
) -> None:
    """A worker SIGKILLed after frame 3 and restarted: the sweep ends as if nothing happened."""
    ep = f"tcp://127.0.0.1:{free_port()}"
    args = ["serve", "--db", str(db_copy), "--bind", ep, "--insecure"]
    procs = [spawn(args, tmp_path / "w1.log")]
    try:
        wait_welcome(ep)
        with OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=1.0, retries=30) as c:

            def restart(_: str) -> None:
                kill(procs[0])
                procs.append(spawn(args, tmp_path / "w2.log"))

            got, final_by = _run_sweep_killing(c, query_frames, 3, restart)
    finally:
        for p in procs:
            kill(p)
    assert ([True] * len(oracle), procs[1].pid) == (
        [same_decision(a, b) for a, b in zip(oracle, got, strict=True)],
        _pid(final_by),
    )


def test_pool_worker_killed_mid_sweep(
    db_copy: Path, tmp_path: Path, query_frames: list, oracle: list
) -> None:
    """In a pool of two, killing the sweep's worker moves the sweep to the other one."""
    stop, eps = threading.Event(), []
    broker = Broker(
        "tcp://127.0.0.1:*", "tcp://127.0.0.1:*", insecure=True, heartbeat_s=0.3, liveness=3
    )
    t = threading.Thread(
        target=broker.run, args=(stop, lambda f, b: eps.extend([f, b])), daemon=True
    )
    t.start()
    procs = []
    try:
        while len(eps) < 2:
            time.sleep(0.02)
        for i in (1, 2):
            procs.append(
                spawn(
                    [
                        "serve",
                        "--db",
                        str(db_copy),
                        "--connect",
                        eps[1],
                        "--insecure",
                        "--heartbeat-s",
                        "0.3",
                    ],
                    tmp_path / f"w{i}.log",
                )
            )
        deadline = time.monotonic() + 30
        while len(broker.members) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        killed: list[int] = []
        with OffloadClient(
            [eps[0]], tmp_path / "spool", insecure=True, timeout_s=1.0, retries=10
        ) as c:

            def kill_it(worker: str) -> None:
                victim = next(p for p in procs if p.pid == _pid(worker))
                kill(victim)
                killed.append(victim.pid)

            got, final_by = _run_sweep_killing(c, query_frames, 3, kill_it)
    finally:
        stop.set()
        t.join(5)
        for p in procs:
            kill(p)
    survivor = next(p.pid for p in procs if p.pid not in killed)
    assert ([True] * len(oracle), survivor) == (
        [same_decision(a, b) for a, b in zip(oracle, got, strict=True)],
        _pid(final_by),
    )


def test_failover_to_second_endpoint(
    db_copy: Path, tmp_path: Path, query_frames: list, oracle: list
) -> None:
    """With two endpoints and no broker, the client moves to the second worker and replays."""
    import shutil
    from contextlib import ExitStack

    from tests.offload.conftest import thread_worker

    db2 = tmp_path / "db2.sqlite"
    shutil.copy(db_copy, db2)
    with ExitStack() as first, thread_worker(db2, name="second") as ep2:
        ep1 = first.enter_context(thread_worker(db_copy, name="first"))
        with OffloadClient(
            [ep1, ep2], tmp_path / "spool", insecure=True, timeout_s=1.0, retries=5
        ) as c:
            got, final_by = _run_sweep_killing(c, query_frames, 3, lambda _: first.close())
    assert ([True] * len(oracle), "second") == (
        [same_decision(a, b) for a, b in zip(oracle, got, strict=True)],
        final_by,
    )


def test_a_robot_resends_at_once_when_its_worker_restarts_mid_end(
    db_copy: Path, tmp_path: Path
) -> None:
    """The worker SIGKILLed 0.05 s into a 36-frame learn's end and started again on its
    port (as systemd does): the client sees the connection drop, resends the end at once,
    and the restarted worker's `unknown_sweep` replays the learn, stored once. Without the
    drop noticed the robot waits out the end's timeout (here 30 s) first."""
    from tests.offload.conftest import render
    from tests.offload.test_multi_robots import visit_rows

    frames = render("bedroom_A", [float(h) for h in range(0, 360, 10)])
    ep = f"tcp://127.0.0.1:{free_port()}"
    args = ["serve", "--db", str(db_copy), "--bind", ep, "--insecure"]
    procs = [spawn(args, tmp_path / "w1.log")]
    try:
        wait_welcome(ep)
        with OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=30.0, retries=1) as c:
            c.start_sweep("learn1", "learn", place="bedroom", visit="A")
            for seq, (h, jpeg) in enumerate(frames):
                c.send_frame("learn1", seq, h, None, jpeg, W, H)
            assert c.decision_for("learn1", len(frames) - 1, 30) is not None

            def restart() -> None:
                kill(procs[0])
                procs.append(spawn(args, tmp_path / "w2.log"))

            killer = threading.Timer(0.05, restart)
            killer.start()
            t0 = time.monotonic()
            final = c.end_sweep("learn1", timeout_s=30.0)
            took = time.monotonic() - t0
            killer.join()
    finally:
        for p in procs:
            kill(p)
    assert (procs[1].pid, True, [("bedroom", "A"), ("kitchen", "A"), ("office", "A")]) == (
        _pid(final.worker),
        took < 30.0,
        visit_rows(db_copy),
    )
