"""A pool broker whose workers fail their CURVE handshake before any key is seen (a worker
given another broker key, or started without CURVE) says so in its `no_worker`, not to
start a worker: the robot's link check quotes it. Real `offload serve --connect`
processes, a real CURVE broker and real keys on loopback."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from offload import keys
from offload.linkcheck import LinkReport, check_link
from offload.pool_members import no_worker_message
from tests.offload.conftest import broker_thread, kill, spawn

pytestmark = pytest.mark.timeout(120)
REFUSED_BY_S = 30.0  # a worker process starts (imports) and is refused well within this


@pytest.fixture
def key_dir(tmp_path: Path) -> Path:
    """The broker's keys: its worker pair and robot r1."""
    keys.init_keys(tmp_path / "keys", ("r1",))
    return tmp_path / "keys"


@contextlib.contextmanager
def _refused_worker(tmp_path: Path, key_dir: Path, worker_args: list[str]) -> Iterator[str]:
    """A CURVE broker with no worker joined (none dropped for missed heartbeats) and a real
    `offload serve --connect` to its backend with `worker_args` (its keys); yields the
    broker's frontend, and kills the worker at the end."""
    with broker_thread(key_dir, liveness=300) as (b, front, back):
        args = ["serve", "--db", str(tmp_path / "p.sqlite"), "--connect", back, *worker_args]
        proc = spawn([*args, "--heartbeat-s", "0.2"], tmp_path / "w.log")
        try:
            yield front
            assert 0 == len(b.members)  # refused throughout
        finally:
            kill(proc)


def _check_until(front: str, key_dir: Path, said: str) -> LinkReport:
    """The robot r1's link check of `front`, made again until its error says `said`, or
    after REFUSED_BY_S the last one."""
    pair = keys.load_keypair(key_dir / "r1.key_secret")
    server = keys.load_public(key_dir / "worker.key")
    deadline = time.monotonic() + REFUSED_BY_S
    while True:
        report = check_link(front, 2.0, server_public_key=server, client_keys=pair)
        if said in (report.error or "") or time.monotonic() > deadline:
            return report
        time.sleep(0.5)


def test_a_worker_given_another_broker_key_is_said_not_to_start_one(
    tmp_path: Path, key_dir: Path
) -> None:
    """A worker whose --keys folder is another `offload keys init`'s (it holds another
    broker key): the link check's `no_worker` says a worker failed its handshake on
    another broker key and to give it this broker's pair, not to start a worker."""
    keys.init_keys(tmp_path / "other", ("r9",))
    said = "one failed its CURVE handshake holding another broker key than this broker's"
    with _refused_worker(tmp_path, key_dir, ["--keys", str(tmp_path / "other")]) as front:
        report = _check_until(front, key_dir, said)
    error = report.error or ""
    assert ("no_worker", True, True, False) == (
        report.kind,
        said in error,
        "The workers run: give each worker this broker's worker.key and worker.key_secret "
        "in its --keys folder" in error,
        "start `offload serve" in error,
    ), error


def test_a_worker_without_curve_is_said_not_to_start_one(tmp_path: Path, key_dir: Path) -> None:
    """A worker started --insecure against a CURVE broker: the link check's `no_worker`
    says a worker connected without CURVE and to give it the keys, not to start one."""
    said = "one connected without CURVE (`offload serve --connect --insecure`)"
    with _refused_worker(tmp_path, key_dir, ["--insecure"]) as front:
        report = _check_until(front, key_dir, said)
    error = report.error or ""
    assert ("no_worker", True, True, False) == (
        report.kind,
        said in error,
        "start each worker with --keys (this broker's worker.key and worker.key_secret), "
        "or run this broker --insecure too" in error,
        "start `offload serve" in error,
    ), error


def test_a_handshake_broken_off_alone_says_what_it_may_be() -> None:
    """A handshake broken off, the only refusal seen (ZeroMQ gives it no cause): the
    `no_worker` message names the possibilities, and to start a worker where none runs."""
    said = no_worker_message(None, ["handshake_broken_off"])
    assert (
        "no offload worker has joined the pool; within the last 90 s something connected to "
        "this broker's backend and closed during the CURVE handshake: a worker started "
        "without CURVE (give it --keys, this broker's worker.key and worker.key_secret), one "
        "that gave up waiting on this broker, or a port check; a worker that runs and does "
        "not join logs `broker_silent`; where none runs, start `offload serve --connect` on "
        "a worker host"
    ) == said
