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
    robot,
    secure_serve,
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
    other_worker, _ = zmq.curve_keypair()
    pair = keys.load_keypair(key_dir / "r1.key_secret")
    with secure_serve(tmp_path, key_dir) as (ep, log):
        with (
            dealer(ep) as plain,
            dealer(ep, setup=lambda s: keys.make_client(s, pair, other_worker)) as stray,
            robot(ep, key_dir, "r1") as r1,
        ):
            # each reconnects every 0.1 s, refused every time, over these SILENT_S
            answers = hello(plain, SILENT_S), hello(stray, SILENT_S), hello(r1)
        time.sleep(0.5)  # the worker's loop drains its monitor every 0.2 s
        refusals = _refusals(log)
    assert (None, None, "welcome") == answers
    by_reason = {e["reason"]: e for e in refusals}
    # the plain robot: ZeroMQ names the mismatch where the worker read the robot's greeting
    # before the robot, seeing it too, closed; else it reports the handshake broken off
    plain = sorted(set(by_reason) & {"no_curve", "handshake_broken_off"})
    assert plain and "wrong_server_key" in by_reason, refusals
    # one line for each kind, however often it was refused in the first QUIET_S
    assert len(refusals) == len(by_reason) == len(plain) + 1
    assert all("worker.insecure" in by_reason[k]["consequence"] for k in plain)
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
    refused = {e["reason"] for e in logs if e["event"] == "worker_handshake_refused"}
    assert 0 == members
    assert refused and refused <= {"no_curve", "handshake_broken_off"}, logs
