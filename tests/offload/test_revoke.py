"""A robot (or a pool's worker) revoked while it is connected, with no restart: its
messages go unanswered and a new connection fails, others go on being served, and its key
copied back it is served again. Real CURVE sockets on loopback, real processes for the
command line and the logs."""

from __future__ import annotations

import json
import shutil
import signal
import time
from pathlib import Path

import pytest
import zmq
from zmq.utils.monitor import recv_monitor_message

from offload import keys
from offload.authorised import CHECK_S
from offload.cli import main
from offload.codec import pack, unpack_header
from offload.protocol import Hello
from tests.offload.conftest import (
    free_port,
    kill,
    request,
    robot,
    run_offload,
    secure_pool,
    spawn,
    thread_worker,
)

# a change to a key folder is seen at the next look, at most CHECK_S after it
SEEN_S = CHECK_S + 0.3
SILENT_S = 1.5  # waited for a reply that must not come (a welcome takes milliseconds)


@pytest.fixture
def key_dir(tmp_path: Path) -> Path:
    """Keys for the worker and robots r1, r2."""
    keys.init_keys(tmp_path / "keys", ("r1", "r2"))
    return tmp_path / "keys"


def hello(sock: object, timeout_s: float = 10.0) -> str | None:
    """The kind of the answer to a hello, or None when none came within `timeout_s`."""
    reply = request(sock, [pack(Hello())], timeout_s)  # type: ignore[arg-type]
    if reply is None:
        return None
    header = unpack_header(reply[0])
    return str(header.get("code", header["kind"]))  # an error by its code: no_worker


def handshake(ep: str, key_dir: Path, name: str, timeout_s: float = 5.0) -> str:
    """How robot `name`'s CURVE handshake with `ep` ends: "succeeded" or "refused" (ZAP)."""
    ends = {zmq.EVENT_HANDSHAKE_SUCCEEDED: "succeeded", zmq.EVENT_HANDSHAKE_FAILED_AUTH: "refused"}
    with robot(ep, key_dir, name) as s:
        monitor = s.get_monitor_socket()
        try:
            deadline = time.monotonic() + timeout_s
            while monitor.poll(max(0, int((deadline - time.monotonic()) * 1000))):
                event = recv_monitor_message(monitor)["event"]
                if event in ends:
                    return ends[event]
            return "no end"
        finally:
            s.disable_monitor()
            monitor.close(linger=0)


def check_revocation(ep: str, key_dir: Path) -> dict[str, object]:
    """Robots r1 and r2 served at `ep`; r1 revoked with `offload keys revoke` while
    connected, then its key copied back, and r3 added with `offload keys add`: what each
    connection was answered, and how new connections' handshakes ended."""
    seen: dict[str, object] = {}
    with robot(ep, key_dir, "r1") as r1, robot(ep, key_dir, "r2") as r2:
        seen["before"] = hello(r1), hello(r2)
        assert 0 == main(["keys", "revoke", str(key_dir), "r1"])
        time.sleep(SEEN_S)
        seen["revoked"] = hello(r1, SILENT_S), hello(r2)
        with robot(ep, key_dir, "r1") as again, robot(ep, key_dir, "r2") as other:
            seen["new connections"] = hello(again, SILENT_S), hello(other)
        seen["handshakes"] = handshake(ep, key_dir, "r1"), handshake(ep, key_dir, "r2")
        shutil.copy(key_dir / "r1.key", key_dir / "robots")
        assert 0 == main(["keys", "add", str(key_dir), "r3"])
        time.sleep(SEEN_S)
        with robot(ep, key_dir, "r1") as again, robot(ep, key_dir, "r3") as new:
            seen["re-authorised, added"] = hello(r1), hello(again), hello(new)
    return seen


SERVED_THEN_REVOKED = {
    "before": ("welcome", "welcome"),
    "revoked": (None, "welcome"),
    "new connections": (None, "welcome"),
    "handshakes": ("refused", "succeeded"),
    "re-authorised, added": ("welcome", "welcome", "welcome"),
}


def test_a_worker_stops_serving_a_revoked_robot_without_restart(
    tmp_path: Path, key_dir: Path
) -> None:
    """`offload serve --bind`: revoked, r1's open connection and a new one get no answer
    while r2 is served; its key back, r1 is served again; the worker never restarted."""
    with thread_worker(tmp_path / "p.sqlite", key_dir, insecure=False) as ep:
        seen = check_revocation(ep, key_dir)
    assert SERVED_THEN_REVOKED == seen


def test_a_pool_broker_stops_serving_a_revoked_robot_without_restart(
    tmp_path: Path, key_dir: Path
) -> None:
    """The same through `offload pool`: the broker checks the robot's key, the worker
    behind it trusts the broker."""
    with secure_pool(tmp_path / "p.sqlite", key_dir) as (_, ep):
        seen = check_revocation(ep, key_dir)
    assert SERVED_THEN_REVOKED == seen


def test_a_revoked_worker_leaves_the_pool_and_rejoins_when_authorised(
    tmp_path: Path, key_dir: Path
) -> None:
    """A worker key removed from workers/: the broker drops the worker at its next message
    (robots are told `no_worker`); copied back, the worker rejoins and serves."""
    with (
        secure_pool(tmp_path / "p.sqlite", key_dir) as (broker, ep),
        robot(ep, key_dir, "r1") as r1,
    ):
        (key_dir / keys.WORKERS_DIR / "worker.key").unlink()
        deadline = time.monotonic() + SEEN_S + 1
        while broker.members and time.monotonic() < deadline:
            time.sleep(0.05)
        gone = len(broker.members), hello(r1)
        time.sleep(1.0)  # its heartbeats and reconnections meanwhile do not bring it back
        still_gone = len(broker.members)
        shutil.copy(key_dir / "worker.key", key_dir / keys.WORKERS_DIR)
        deadline = time.monotonic() + 20
        while not broker.members and time.monotonic() < deadline:
            time.sleep(0.05)
        back = len(broker.members), hello(r1)
    assert ((0, "no_worker"), 0, (1, "welcome")) == (gone, still_gone, back)


def _events(log: Path, name: str) -> list[dict]:
    lines = log.read_text().splitlines()
    return [
        e for e in map(json.loads, filter(lambda s: s.startswith("{"), lines)) if e["event"] == name
    ]


def test_a_serving_process_logs_a_revoked_robot_once_and_keeps_keys_over_a_junk_file(
    tmp_path: Path, key_dir: Path
) -> None:
    """`offload serve` as a process, `offload keys revoke` as another: the revoked robot's
    requests are dropped and logged once (`robot_revoked`); a junk file put in robots/
    then is logged once, naming it, and keeps the keys read before: r2 served, r1 copied
    back not yet; the junk removed, r1 is served."""
    log = tmp_path / "w.log"
    ep = f"tcp://127.0.0.1:{free_port()}"
    db = tmp_path / "p.sqlite"
    proc = spawn(
        ["serve", "--db", str(db), "--bind", ep, "--keys", str(key_dir), "--json-logs"], log
    )
    try:
        deadline = time.monotonic() + 30
        while not _events(log, "serving") and time.monotonic() < deadline:
            assert proc.poll() is None, log.read_text()
            time.sleep(0.1)
        with robot(ep, key_dir, "r1") as r1, robot(ep, key_dir, "r2") as r2:
            served = hello(r1), hello(r2)
            revoked = run_offload("keys", "revoke", key_dir, "r1")
            time.sleep(SEEN_S)
            dropped = [hello(r1, SILENT_S) for _ in range(3)]
            junk = key_dir / "robots" / "junk.key"
            junk.write_text("junk\n")
            shutil.copy(key_dir / "r1.key", key_dir / "robots")
            time.sleep(3 * CHECK_S)  # three looks at the folder
            kept = hello(r1, SILENT_S), hello(r2)
            junk.unlink()
            time.sleep(SEEN_S)
            fixed = hello(r1)
        proc.send_signal(signal.SIGTERM)
        proc.wait(10)
    finally:
        kill(proc)
    assert (0, f"removed {key_dir / 'robots' / 'r1.key'}\n") == (revoked.returncode, revoked.stdout)
    assert (("welcome", "welcome"), [None] * 3) == (served, dropped)
    assert ((None, "welcome"), "welcome") == (kept, fixed)
    r1_key = keys.load_public(key_dir / "r1.key").decode()
    assert [r1_key[:8]] == [e["key"] for e in _events(log, "robot_revoked")]
    (error,) = _events(log, "authorised_keys_not_reloaded")
    assert f"{junk}: not a CURVE certificate" in error["error"]
    reloads = [(e["added"], e["removed"]) for e in _events(log, "authorised_keys_reloaded")]
    assert [([], [r1_key[:8]]), ([r1_key[:8]], [])] == reloads
