"""A robot's key removed from the authorised keys while it is mid-sweep: the process that
authenticates robots (a worker, or behind a pool the broker) looks at the folder while it
serves, so the sweep's next frame goes unanswered, with no restart of anything; behind a
pool no worker (restarted or not) serves it."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from offload import keys
from offload.authorised import CHECK_S
from offload.pool_worker import serve_connect
from offload.worker import Worker
from robotd.errors import WorkerUnavailableError
from tests.offload.conftest import free_port, request, robot, thread_worker
from tests.offload.test_multi_failover import broker, wait_members
from tests.offload.test_multi_robots import ask, kind, localise


@pytest.fixture
def key_dir(tmp_path: Path) -> Path:
    """Keys for the worker and one robot, r1."""
    keys.init_keys(tmp_path / "keys", ("r1",))
    return tmp_path / "keys"


def revoke(key_dir: Path, name: str) -> None:
    (key_dir / keys.ROBOTS_DIR / f"{name}.key").unlink()


def test_a_removed_key_ends_its_sweep_without_a_restart(
    db_copy: Path, key_dir: Path, query_frames: list
) -> None:
    """Removed mid-sweep, the robot's next frame gets no answer within a client's timeout,
    and its client, connecting anew, finds no worker holding its key: the worker never
    restarted."""
    from offload.client import OffloadClient

    with thread_worker(db_copy, key_dir, insecure=False) as ep:
        with robot(ep, key_dir, "r1") as r1:
            assert "decision" == kind(ask(r1, localise("q", 0, query_frames[0])))
            revoke(key_dir, "r1")
            time.sleep(CHECK_S + 0.3)  # the worker looks at robots/ at most this often
            unanswered = request(r1, localise("q", 1, query_frames[1]), timeout_s=2.0)
        with (
            OffloadClient(
                [ep],
                key_dir.parent / "spool",
                server_public_key=key_dir / "worker.key",
                client_keys=key_dir / "r1.key_secret",
                timeout_s=0.3,
                retries=1,
            ) as c,
            pytest.raises(WorkerUnavailableError) as refused,
        ):
            c.ping(timeout_s=0.3)
    assert (None, True) == (unanswered, "does it hold this robot's key" in str(refused.value))


@contextlib.contextmanager
def pool_worker(db: Path, key_dir: Path, back: int, name: str) -> Iterator[None]:
    """A worker `name` joined to the broker at port `back`, in a thread."""
    stop = threading.Event()

    def work() -> None:
        w = Worker(db, name=name)  # SQLite wants its own thread
        try:
            serve_connect(w, f"tcp://127.0.0.1:{back}", key_dir, stop=stop, heartbeat_s=0.2)
        finally:
            w.close()

    t = threading.Thread(target=work, daemon=True)
    t.start()
    try:
        yield
    finally:
        stop.set()
        t.join(10)


def test_behind_a_pool_the_broker_revokes_whichever_worker_serves(
    db_copy: Path, key_dir: Path, query_frames: list
) -> None:
    """Behind a pool the broker authenticates robots: a removed key's next frame goes
    unanswered with no restart, and a worker restarted behind it changes nothing."""
    front, back = free_port(), free_port()
    ep = f"tcp://127.0.0.1:{front}"
    with broker(key_dir, front, back) as b, robot(ep, key_dir, "r1") as r1:
        with pool_worker(db_copy, key_dir, back, "w1"):
            wait_members(b, 1)
            assert "decision" == kind(ask(r1, localise("q", 0, query_frames[0])))
            revoke(key_dir, "r1")
            time.sleep(CHECK_S + 0.3)  # the broker looks at robots/ at most this often
            unanswered = [request(r1, localise("q", 1, query_frames[1]), timeout_s=2.0)]
        # the old worker's connection is gone: the broker drops it at its first send
        with pool_worker(db_copy, key_dir, back, "w2"):
            deadline = time.monotonic() + 10
            while b"w2" not in b.members and time.monotonic() < deadline:
                time.sleep(0.02)
            unanswered.append(request(r1, localise("q2", 0, query_frames[0]), timeout_s=2.0))
    assert [None, None] == unanswered
