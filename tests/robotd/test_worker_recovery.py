"""robotd (its real Daemon, in-process on the sim base) sweeping against `offload serve
--bind` processes that are SIGKILLed mid-sweep: restarted by hand, not restarted with a
second endpoint given, not restarted with none."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from offload.spool import Spool
from robotd.inprocess import InProcess
from robotd.settings import load_settings
from robotd.stack import Stack, free_port
from tests.offload.conftest import kill, spawn, wait_welcome

pytestmark = pytest.mark.timeout(90)
KITCHEN = "sim://?world=demo&place=kitchen&speed=8&heading=37&seed=5"
OFFICE = "sim://?world=demo&place=office&speed=8&heading=37&seed=5"
FRAMES, STEP_DEG = 12, 30.0


class Workers:
    """`offload serve --bind` processes on fixed ports, started and SIGKILLed by name."""

    def __init__(self, root: Path, db: Path) -> None:
        self.root, self.db, self.procs, self.started = root, db, {}, 0
        self.endpoints = {n: f"tcp://127.0.0.1:{free_port()}" for n in ("a", "b")}

    def start(self, name: str) -> None:
        args = ["serve", "--db", str(self.db), "--bind", self.endpoints[name], "--insecure"]
        self.started += 1
        self.procs[name] = spawn(args, self.root / f"w{self.started}.log")

    def kill(self, name: str) -> None:
        kill(self.procs[name])

    def close(self) -> None:
        for p in self.procs.values():
            kill(p)


@pytest.fixture
def workers(tmp_path: Path) -> Iterator[Workers]:
    w = Workers(tmp_path, tmp_path / "places.sqlite")
    try:
        yield w
    finally:
        w.close()


def _robot(tmp_path: Path, endpoints: list[str], **worker: Any) -> InProcess:
    cfg = Stack(tmp_path).robotd_config(
        "r",
        "sim://",
        "sim://?robot=sim",
        endpoints[0],
        insecure=True,
        worker={
            "endpoints": endpoints,
            "reply_timeout_s": 2.0,
            "retries": 2,
            "decision_timeout_s": 20.0,
            **worker,
        },
        sweep={"settle_s": 0.0},
        jobs={"retry_after_s": 0.0, "max_attempts": 2},
    )
    return InProcess(load_settings(cfg), KITCHEN)


def _when_spooled(rp: InProcess, n: int, then: Callable[[], None]) -> threading.Thread:
    """Call `then` once some sweep has `n` frames spooled (the frame after n-1 answered)."""
    spool = Spool(rp.daemon.s.spool_dir)

    def watch() -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            for sweep in spool.sweeps():
                if len(spool.seqs(sweep)) >= n:
                    then()
                    return
            time.sleep(0.01)

    t = threading.Thread(target=watch, daemon=True)
    t.start()
    return t


def _teach_office(rp: InProcess) -> None:
    """A second place, so that a localise in the kitchen can be told from it."""
    rp.put_down(OFFICE)
    assert "succeeded" == rp.run("learn", place="office", visit="A", frames=FRAMES).state
    rp.put_down(KITCHEN)


def _decided(job: Any) -> tuple[str | None, str]:
    d = job.result["decision"]
    return d["best_place"], d["status"]


def _run(rp: InProcess, kind: str, **params: Any) -> tuple[Any, float]:
    t0 = time.monotonic()
    job = rp.run(kind, frames=FRAMES, step_deg=STEP_DEG, **params)
    return job, time.monotonic() - t0


def test_worker_restarted_mid_learn_and_mid_localise(workers: Workers, tmp_path: Path) -> None:
    """Killed after frame 3 and restarted on its port: the learn is stored whole and the
    localise decides as one not interrupted, each job succeeding at its first attempt."""
    workers.start("a")
    wait_welcome(workers.endpoints["a"])
    restarted: list[float] = []

    def restart() -> None:
        workers.kill("a")
        workers.start("a")
        restarted.append(time.monotonic())

    rp = _robot(tmp_path, [workers.endpoints["a"]])
    try:
        _when_spooled(rp, 4, restart)
        learn, learn_s = _run(rp, "learn", place="kitchen", visit="A")
        _teach_office(rp)
        plain, plain_s = _run(rp, "localise", full=True)
        _when_spooled(rp, 4, restart)
        loc, loc_s = _run(rp, "localise", full=True)
    finally:
        rp.close()
    print(f"learn {learn_s:.1f} s, localise {plain_s:.1f} s, killed {loc_s:.1f} s")
    assert (
        ("succeeded", 1, FRAMES),
        ("succeeded", 1, _decided(plain)),
        2,
    ) == (
        (learn.state, learn.attempts, learn.result["stored"]["sets"]),
        (loc.state, loc.attempts, _decided(loc)),
        len(restarted),
    )


def test_worker_killed_with_a_second_endpoint(workers: Workers, tmp_path: Path) -> None:
    """Killed for good mid-localise with a second worker given: the sweep moves at once,
    not after its reply timeout (8 s here; before, each frame robotd sent after the drop was
    seen pushed the move back to it)."""
    workers.start("a")
    wait_welcome(workers.endpoints["a"])
    rp = _robot(tmp_path, [workers.endpoints["a"], workers.endpoints["b"]], reply_timeout_s=8.0)
    try:
        assert "succeeded" == _run(rp, "learn", place="kitchen", visit="A")[0].state
        _teach_office(rp)
        workers.start("b")  # after the learn: it loads the place at its start
        wait_welcome(workers.endpoints["b"])
        plain, plain_s = _run(rp, "localise", full=True)
        _when_spooled(rp, 4, lambda: workers.kill("a"))
        loc, loc_s = _run(rp, "localise", full=True)
    finally:
        rp.close()
    print(f"localise {plain_s:.1f} s, killed {loc_s:.1f} s")
    assert ("succeeded", 1, _decided(plain), True) == (
        loc.state,
        loc.attempts,
        _decided(loc),
        loc_s < plain_s + 4.0,
    )


def test_worker_killed_and_none_left(workers: Workers, tmp_path: Path) -> None:
    """Killed for good with no other endpoint: each attempt gives up after its retries (a
    drop, then timeouts) and the job ends failed after jobs.max_attempts, naming the worker."""
    workers.start("a")
    wait_welcome(workers.endpoints["a"])
    rp = _robot(tmp_path, [workers.endpoints["a"]])
    try:
        assert "succeeded" == _run(rp, "learn", place="kitchen", visit="A")[0].state
        _when_spooled(rp, 4, lambda: workers.kill("a"))
        first, first_s = _run(rp, "localise", full=True)
        t0 = time.monotonic()
        assert rp.daemon.run_once()
        second_s = time.monotonic() - t0
        last = rp.store.get(first.id)
    finally:
        rp.close()
    print(f"attempt 1 {first_s:.1f} s, attempt 2 {second_s:.1f} s: {last.error}")
    assert ("interrupted", "failed", True) == (
        first.state,
        last.state,
        (last.error or "").startswith("offload worker unavailable: no offload worker answered"),
    )
