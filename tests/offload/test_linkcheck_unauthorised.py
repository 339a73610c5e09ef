"""Where the link check's `unauthorised` sends the lab: behind a pool the robot keys are the
broker's, so an endpoint that answered the check as a pool broker is told to authorise the
robot on the broker's host; one that never answered, on whichever host holds its robot
keys. Real CURVE broker, worker and keys on loopback; the robot revoked with `offload keys
revoke`."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import zmq.auth

from offload import keys
from offload.linkcheck import LinkReport, check_link
from tests.offload.conftest import run_offload, secure_pool, thread_worker
from tests.offload.test_revoke import SEEN_S

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def key_dir(tmp_path: Path) -> Path:
    """Keys for the worker and robot r1."""
    keys.init_keys(tmp_path / "keys", ("r1",))
    return tmp_path / "keys"


def _check(ep: str, key_dir: Path, name: str = "r1") -> LinkReport:
    """Robot `name`'s link check of `ep`."""
    pair = keys.load_keypair(key_dir / f"{name}.key_secret")
    server = keys.load_public(key_dir / "worker.key")
    return check_link(ep, 2.0, server_public_key=server, client_keys=pair)


def test_a_robot_revoked_at_a_pool_that_answered_is_told_the_brokers_host(
    tmp_path: Path, key_dir: Path
) -> None:
    """r1 checked through a pool (ok, a pool broker), then revoked on the broker: its
    check is `unauthorised` and says to authorise it on the broker's host, not the
    worker's."""
    with secure_pool(tmp_path / "p.sqlite", key_dir) as (_, front):
        before = _check(front, key_dir)
        assert 0 == run_offload("keys", "revoke", key_dir, "r1").returncode
        time.sleep(SEEN_S)
        after = _check(front, key_dir)
    error = after.error or ""
    assert (True, "unauthorised", True, False) == (
        before.pool is not None,
        after.kind,
        "it answered as a pool broker before, and a pool's robot keys are its "
        "broker's (its workers hold none): authorise the robot on the broker's host: "
        "`offload keys add DIR NAME` there" in error,
        "worker's host" in error,
    ), error


def test_an_endpoint_that_never_answered_is_told_both_hosts(tmp_path: Path, key_dir: Path) -> None:
    """A robot whose pair was never copied into robots/, at a worker it never reached: its
    `unauthorised` cannot tell a worker from a pool's frontend, so it names both hosts."""
    zmq.auth.create_certificates(key_dir, "stranger")  # beside r1, not in robots/
    with thread_worker(tmp_path / "p.sqlite", keys_dir=key_dir, insecure=False) as ep:
        report = _check(ep, key_dir, "stranger")
    error = report.error or ""
    assert ("unauthorised", True) == (
        report.kind,
        "authorise the robot where this endpoint's robot keys are: on the worker's host, or, "
        "where it is a pool broker's --frontend, on the broker's host (a pool's workers hold "
        "no robot keys)" in error,
    ), error
