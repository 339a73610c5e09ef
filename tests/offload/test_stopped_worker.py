"""A pool worker dropped for missed heartbeats while in fact alive (SIGSTOPped for longer
than heartbeat x liveness, then SIGCONTed) in the middle of storing a learn: the robot
replays on the other worker at once, and the woken worker's late answer changes nothing."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import pytest

from offload import keys
from tests.offload.conftest import H, W, wait_log
from tests.offload.test_multi_failover import client, joined_pool, teach_bedroom
from tests.offload.test_multi_robots import visit_rows

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def key_dir(tmp_path: Path) -> Path:
    """Keys for the worker (and pool) and two robots."""
    keys.init_keys(tmp_path / "keys", ("r1", "r2"))
    return tmp_path / "keys"


def test_a_worker_stopped_while_it_stores_a_learn(
    db_copy: Path,
    tmp_path: Path,
    key_dir: Path,
    query_frames: list,
) -> None:
    """Stopped 0.05 s into a learn's end for 3 s (the broker drops it after 1 s of missed
    heartbeats): the robot's final comes from the other worker; woken, the worker finds the
    visit stored (answered `already_stored`, to no one), the visit is stored once, and the
    pool serves on. The final's time is bounded by half the end's 30 s timeout, no tighter:
    after the broker's word the other worker extracts all 36 frames again, about 2 s on an
    idle machine and 5.1 s in a loaded CI run, where a 6 s bound failed."""
    with (
        joined_pool(db_copy, key_dir, tmp_path) as (ep, procs),
        client(ep, key_dir, "r1", tmp_path / "s1", timeout_s=30.0, retries=0) as c1,
        client(ep, key_dir, "r2", tmp_path / "s2") as c2,
    ):
        ack, victim = teach_bedroom(c1, procs)
        log = tmp_path / f"w{procs.index(victim) + 1}.log"
        # the learn's end is stored on its worker's learn thread; stop it meanwhile
        stopper = threading.Timer(0.05, victim.send_signal, (signal.SIGSTOP,))
        t0 = time.monotonic()
        stopper.start()
        try:
            final = c1.end_sweep("learn1", timeout_s=30.0)
            took_s = time.monotonic() - t0
        finally:
            stopper.join()
            time.sleep(max(0.0, 3.0 - (time.monotonic() - t0)))
            victim.send_signal(signal.SIGCONT)
        woke = wait_log(log, "visit_already_stored", 15)
        c2.start_sweep("q", "localise")
        for seq, (h, jpeg) in enumerate(query_frames):
            c2.send_frame("q", seq, h, None, jpeg, W, H)
        q = c2.end_sweep("q", timeout_s=10.0)
    assert (True, True, "kitchen", [("bedroom", "A"), ("kitchen", "A"), ("office", "A")]) == (
        final.worker != ack.worker and took_s < 15.0,
        woke,
        q.decision.best_place if q.decision else None,
        visit_rows(db_copy),
    )
