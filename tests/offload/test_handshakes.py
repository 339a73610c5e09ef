"""A client refused inside ZeroMQ's CURVE handshake (no CURVE at all, or another worker's
public key) is logged by the secure worker or broker it tried, once for many reconnects,
saying what to change; a robot with the right keys is served meanwhile. Real processes
and real CURVE sockets on loopback."""

from __future__ import annotations

import json
import time
from pathlib import Path

import structlog
import zmq

from offload import keys
from offload.protocol import READY
from tests.offload.conftest import (
    broker_thread,
    dealer,
    free_port,
    kill,
    robot,
    spawn,
    wait_log,
)
from tests.offload.test_revoke import SILENT_S, hello


def _refusals(log: Path) -> list[dict]:
    lines = [json.loads(s) for s in log.read_text().splitlines() if s.startswith("{")]
    return [e for e in lines if e["event"] == "robot_handshake_refused"]


def test_a_robot_without_curve_or_with_another_workers_key_is_logged(tmp_path: Path) -> None:
    """`offload serve` logs a plain robot and one holding another worker's key once
    each (each refused many times over SILENT_S), naming what to change; r1 is served."""
    keys.init_keys(tmp_path / "keys", ("r1",))
    key_dir = tmp_path / "keys"
    log = tmp_path / "w.log"
    ep = f"tcp://127.0.0.1:{free_port()}"
    args = ["serve", "--db", str(tmp_path / "p.sqlite"), "--bind", ep, "--keys", str(key_dir)]
    proc = spawn([*args, "--json-logs"], log)
    other_worker, _ = zmq.curve_keypair()
    pair = keys.load_keypair(key_dir / "r1.key_secret")
    try:
        assert wait_log(log, '"serving"', 30), log.read_text()
        with (
            dealer(ep) as plain,
            dealer(ep, setup=lambda s: keys.make_client(s, pair, other_worker)) as stray,
            robot(ep, key_dir, "r1") as r1,
        ):
            # each reconnects every 0.1 s, refused every time, over these SILENT_S
            answers = hello(plain, SILENT_S), hello(stray, SILENT_S), hello(r1)
        time.sleep(0.5)  # the worker's loop drains its monitor every 0.2 s
        refusals = _refusals(log)
    finally:
        kill(proc)
    assert (None, None, "welcome") == answers
    by_reason = {e["reason"]: e for e in refusals}
    # one line each, however often the two were refused in the first QUIET_S
    assert ["no_curve", "wrong_server_key"] == sorted(e["reason"] for e in refusals)
    assert "worker.insecure" in by_reason["no_curve"]["consequence"]
    assert "worker.server_public_key" in by_reason["wrong_server_key"]["consequence"]
    assert all(e["refused"] == 1 and e["endpoint"] == ep for e in refusals)


def test_a_pool_worker_without_curve_is_logged_by_the_broker(tmp_path: Path) -> None:
    """The broker watches both sides: a worker joining its backend without CURVE."""
    keys.init_keys(tmp_path / "keys", ("r1",))
    with (
        structlog.testing.capture_logs() as logs,
        broker_thread(tmp_path / "keys") as (broker, _, back),
        dealer(back) as plain_worker,
    ):
        plain_worker.send(READY)  # never delivered: the handshake fails first
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not any(
            e["event"] == "worker_handshake_refused" for e in logs
        ):
            time.sleep(0.05)
        members = len(broker.members)
    refused = [e for e in logs if e["event"] == "worker_handshake_refused"]
    assert (0, ["no_curve"]) == (members, [e["reason"] for e in refused])
