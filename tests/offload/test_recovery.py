"""Recovery from workers that die (real processes, restarted as systemd would): one that
dies on the same frame every time makes the client give up within its retries, each crash
counting as a try, instead of replaying the sweep until its replay limit; a pool's worker
restarted is used as soon as it rejoins, not after the client's timeout."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from offload.client import OffloadClient
from offload.pool import Broker
from robotd.errors import WorkerUnavailableError
from tests.offload.conftest import (
    ROOT,
    H,
    W,
    broker_thread,
    free_port,
    kill,
    same_decision,
    spawn,
    wait_welcome,
)

pytestmark = pytest.mark.timeout(60)
CRASH_SEQ = 3
CRASHED = 70  # crashing_worker's exit code


class Supervisor:
    """Keeps one crashing worker process running (Restart=always); `crashes` counts its
    deaths on CRASH_SEQ."""

    def __init__(self, db: Path, mode: str, endpoint: str, log: Path) -> None:
        self.args = [sys.executable, "-m", "tests.offload.crashing_worker", str(db), mode]
        self.args += [endpoint, str(CRASH_SEQ)]
        self.log, self.crashes = log, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            with open(self.log, "ab") as out:
                p = subprocess.Popen(self.args, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
            while p.poll() is None and not self._stop.is_set():
                time.sleep(0.02)
            # a crash the client saw (its connection dropped) may not have been reaped yet
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(1)
            kill(p)
            self.crashes += p.returncode == CRASHED

    def close(self) -> None:
        """Stop restarting and reap the worker; safe to call twice."""
        self._stop.set()
        self._thread.join(15)


def _localise(c: OffloadClient, frames: list) -> None:
    c.start_sweep("s", "localise")
    for seq, (h, jpeg) in enumerate(frames):
        c.send_frame("s", seq, h, None, jpeg, W, H)
    c.end_sweep("s", timeout_s=5)


@pytest.fixture
def bound(db_copy: Path, tmp_path: Path) -> Iterator[tuple[Supervisor, str]]:
    ep = f"tcp://127.0.0.1:{free_port()}"
    sup = Supervisor(db_copy, "bind", ep, tmp_path / "w.log")
    try:
        wait_welcome(ep)
        yield sup, ep
    finally:
        sup.close()


def test_worker_dying_on_one_frame_gives_up_within_retries(
    bound: tuple[Supervisor, str], tmp_path: Path, query_frames: list
) -> None:
    """Each drop of the connection on the same frame is a try: retries + 1 crashes, then
    WorkerUnavailableError saying the connection dropped (before: replays until the limit)."""
    sup, ep = bound
    # timeout_s above the worker's restart, so that only the crashes count
    with (
        OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=5.0, retries=2) as c,
        pytest.raises(WorkerUnavailableError) as err,
    ):
        _localise(c, query_frames)
    sup.close()  # reaps the last crash
    assert (3, True) == (sup.crashes, "dropped before an answer" in str(err.value))


@pytest.fixture
def pool() -> Iterator[tuple[Broker, str, str]]:
    """A broker in a thread (beating every 0.2 s); yields it, its frontend and backend."""
    with broker_thread(liveness=5) as b:
        yield b


def test_pool_worker_dying_on_one_frame_gives_up_within_retries(
    pool: tuple[Broker, str, str], db_copy: Path, tmp_path: Path, query_frames: list
) -> None:
    """Behind a broker each worker it loses (answered unknown_sweep by the broker) is a try,
    as is each wait for one to rejoin (before: replays until the limit, 5 s a wait)."""
    broker, front, back = pool
    sup = Supervisor(db_copy, "connect", back, tmp_path / "w.log")
    try:
        _wait_members(broker, 1)
        with (
            OffloadClient(
                [front], tmp_path / "spool", insecure=True, timeout_s=5.0, retries=2
            ) as c,
            pytest.raises(WorkerUnavailableError) as err,
        ):
            _localise(c, query_frames)
    finally:
        sup.close()
    assert (True, True) == (1 <= sup.crashes <= 3, "broker" in str(err.value))


def test_pool_worker_restarted_is_used_once_it_rejoins(
    pool: tuple[Broker, str, str], db_copy: Path, tmp_path: Path, query_frames: list, oracle: list
) -> None:
    """A pool's only worker SIGKILLed before the end and restarted: the end the broker
    answered `no_worker` goes again soon after the worker rejoins, not its timeout later."""
    broker, front, back = pool
    args = ["serve", "--db", str(db_copy), "--connect", back, "--insecure"]
    args += ["--heartbeat-s", "0.2"]
    procs = [spawn(args, tmp_path / "w1.log")]
    try:
        _wait_members(broker, 1)
        with OffloadClient(
            [front], tmp_path / "spool", insecure=True, timeout_s=10.0, retries=3
        ) as c:
            c.start_sweep("s", "localise")
            for seq, (h, jpeg) in enumerate(query_frames):
                c.send_frame("s", seq, h, None, jpeg, W, H)
            answers = [c.decision_for("s", i, 30) for i in range(len(query_frames))]
            kill(procs[0])
            procs.append(spawn(args, tmp_path / "w2.log"))
            _wait_members(broker, 0)
            t0 = time.monotonic()
            final = c.end_sweep("s", timeout_s=10)  # no worker now: answered no_worker
            took_s = time.monotonic() - t0
    finally:
        for p in procs:
            kill(p)
    got = [a.model_dump() for a in answers] + [final.decision.model_dump()]  # type: ignore[union-attr]
    assert ([True] * len(oracle), True) == (
        [same_decision(a, b) for a, b in zip(oracle, got, strict=True)],
        took_s < 6.0,
    ), took_s


def _wait_members(broker: Broker, n: int) -> None:
    """Until the broker has `n` workers."""
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if len(broker.members) == n:
            return
        time.sleep(0.01)
    raise TimeoutError(f"the broker has {len(broker.members)} workers, not {n}")


def test_end_to_a_worker_gone_for_good_fails_by_the_frame_timeout(
    db_copy: Path, tmp_path: Path, query_frames: list
) -> None:
    """The end sent after the only worker was killed, none restarted: with no connection up
    no worker can be storing it, so each try lasts the frame timeout (1 s), not the end's
    (20 s here, a minute in robotd)."""
    ep = f"tcp://127.0.0.1:{free_port()}"
    proc = spawn(["serve", "--db", str(db_copy), "--bind", ep, "--insecure"], tmp_path / "w.log")
    try:
        wait_welcome(ep)
        with OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=1.0, retries=1) as c:
            c.start_sweep("s", "localise")
            for seq, (h, jpeg) in enumerate(query_frames):
                c.send_frame("s", seq, h, None, jpeg, W, H)
            assert c.decision_for("s", len(query_frames) - 1, 30) is not None
            kill(proc)
            t0 = time.monotonic()
            with pytest.raises(WorkerUnavailableError):
                c.end_sweep("s", timeout_s=20)
            took_s = time.monotonic() - t0
    finally:
        kill(proc)
    assert took_s < 5.0, took_s
