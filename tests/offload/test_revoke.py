"""A robot (or a pool's worker) revoked while it is connected, with no restart: its
messages go unanswered and a new connection fails, others go on being served, and its key
copied back it is served again. Real CURVE sockets on loopback, real processes for the
command line and the logs."""

from __future__ import annotations

import contextlib
import json
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zmq
import zmq.auth
from zmq.utils.monitor import recv_monitor_message

from offload import keys
from offload.authorised import CHECK_S
from offload.cli import main
from offload.codec import pack, unpack_header
from offload.pool import Broker
from offload.protocol import HEARTBEAT, READY, Hello
from tests.offload.conftest import (
    broker_thread,
    dealer,
    free_port,
    kill,
    members_after,
    request,
    robot,
    run_offload,
    secure_pool,
    secure_serve,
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
    """How the CURVE handshake with `ep` of a client holding `name`'s pair ends:
    "succeeded" or "refused" (by ZAP)."""
    ends = {zmq.EVENT_HANDSHAKE_SUCCEEDED: "succeeded", zmq.EVENT_HANDSHAKE_FAILED_AUTH: "refused"}
    pair = keys.load_keypair(key_dir / name)
    server = keys.load_public(key_dir / "worker.key")
    monitors = []

    def setup(s: zmq.Socket) -> None:  # watched from before it connects
        keys.make_client(s, pair, server)
        monitors.append(s.get_monitor_socket())

    with dealer(ep, setup=setup) as s:
        try:
            deadline = time.monotonic() + timeout_s
            while monitors[0].poll(max(0, int((deadline - time.monotonic()) * 1000))):
                event = recv_monitor_message(monitors[0])["event"]
                if event in ends:
                    return ends[event]
            return "no end"
        finally:
            s.disable_monitor()
            monitors[0].close(linger=0)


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


@contextlib.contextmanager
def lone_broker(key_dir: Path) -> Iterator[tuple[Broker, str, str]]:
    """A CURVE broker in a thread with no worker, dropping none for missed heartbeats
    within a test; yields it, its frontend and its backend."""
    with broker_thread(key_dir, liveness=300) as b:
        yield b


def test_a_revoked_worker_key_is_dropped_from_the_pool(key_dir: Path) -> None:
    """A worker key removed from workers/: the broker drops the worker at its next message
    and ignores the ones after (robots are told `no_worker`), a new connection with it is
    refused; copied back, a worker holding it joins again. (A raw socket speaks for the
    worker: `serve_connect` cannot send once its handshake is refused.)"""
    with lone_broker(key_dir) as (b, front, back), robot(front, key_dir, "r1") as r1:
        with robot(back, key_dir, "worker") as w:
            w.send(READY, zmq.NOBLOCK)
            joined = members_after(b, 1, 5)
            (key_dir / keys.WORKERS_DIR / "worker.key").unlink()
            time.sleep(SEEN_S)
            w.send(HEARTBEAT, zmq.NOBLOCK)
            dropped = members_after(b, 0, 2)
            w.send(READY, zmq.NOBLOCK)
            w.send(HEARTBEAT, zmq.NOBLOCK)
            time.sleep(0.5)
            still = len(b.members), hello(r1)
        refused = handshake(back, key_dir, "worker")
        shutil.copy(key_dir / "worker.key", key_dir / keys.WORKERS_DIR)
        time.sleep(SEEN_S)
        with robot(back, key_dir, "worker") as w:
            w.send(READY, zmq.NOBLOCK)
            again = members_after(b, 1, 5)
    assert (1, 0, (0, "no_worker"), "refused", 1) == (joined, dropped, still, refused, again)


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


def test_a_revoked_pool_worker_process_rejoins_once_restored_and_stops(
    tmp_path: Path, key_dir: Path
) -> None:
    """A real `offload serve --connect`: its key removed from workers/, the broker drops
    it and refuses its reconnections; its key copied back, it joins again by itself (its
    sends never block on a connection the broker refused), and SIGTERM stops it (exit 0).
    Before, its first send after the refused handshake blocked for ever, even SIGTERM."""
    with _worker_revoked(tmp_path, key_dir) as (b, _, proc, joined, dropped):
        time.sleep(2.0)  # its handshakes refused meanwhile
        shutil.copy(key_dir / "worker.key", key_dir / keys.WORKERS_DIR)
        again = members_after(b, 1, 20)
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(10)
    assert (1, 0, 1, 0) == (joined, dropped, again, code)


@contextlib.contextmanager
def _worker_revoked(
    tmp_path: Path, key_dir: Path
) -> Iterator[tuple[Any, str, subprocess.Popen[bytes], int, int]]:
    """A real `offload serve --connect` joined to a broker, then its key removed from the
    broker's workers/: (broker, its frontend, the worker's process, the workers joined
    before, and after the removal). The worker is killed at the end."""
    with lone_broker(key_dir) as (b, front, back):
        args = ["serve", "--db", str(tmp_path / "p.sqlite"), "--connect", back]
        proc = spawn([*args, "--keys", str(key_dir), "--heartbeat-s", "0.2"], tmp_path / "w.log")
        try:
            joined = members_after(b, 1, 30)
            (key_dir / keys.WORKERS_DIR / "worker.key").unlink()
            yield b, front, proc, joined, members_after(b, 0, 5)
        finally:
            kill(proc)


def test_a_revocation_is_logged_while_no_robot_speaks(tmp_path: Path, key_dir: Path) -> None:
    """`offload keys revoke` beside a serving `offload serve` that no robot talks to: the
    worker logs the change (`authorised_keys_reloaded`, the key removed) within about a
    second, so the lab sees it took, not only once the robot next speaks."""
    with secure_serve(tmp_path, key_dir) as (_, log):
        assert 0 == run_offload("keys", "revoke", key_dir, "r2").returncode
        deadline = time.monotonic() + 3 * CHECK_S
        while not _events(log, "authorised_keys_reloaded") and time.monotonic() < deadline:
            time.sleep(0.1)
        reloads = [e["removed"] for e in _events(log, "authorised_keys_reloaded")]
    assert [[keys.load_public(key_dir / "r2.key").decode()[:8]]] == reloads


def test_a_robot_key_never_authorised_is_refused_and_logged_naming_it(
    tmp_path: Path, key_dir: Path
) -> None:
    """A robot whose pair was made but never copied into robots/ gets no reply (its client
    only times out), and `offload serve` logs the refusal (`robot_refused`) with the key's
    first characters, so the lab can tell which robot it was; r1 is served meanwhile."""
    zmq.auth.create_certificates(key_dir, "stranger")  # beside r1 and r2, not in robots/
    with secure_serve(tmp_path, key_dir) as (ep, log):
        with robot(ep, key_dir, "stranger") as stranger, robot(ep, key_dir, "r1") as r1:
            answers = hello(stranger, SILENT_S), hello(r1)
        refused = [e["key"] for e in _events(log, "robot_refused")]
    stranger_key = keys.load_public(key_dir / "stranger.key").decode()
    assert ((None, "welcome"), [stranger_key[:8]]) == (answers, refused)


def test_a_pool_whose_workers_are_refused_says_so_not_to_start_one(
    tmp_path: Path, key_dir: Path
) -> None:
    """Every worker's key revoked (workers/worker.key removed) while a real `offload serve
    --connect` serves: the broker drops it, the link check's `no_worker` says workers tried
    to join and were refused, naming the key and the folder, not to start a worker."""
    from offload.linkcheck import check_link

    pair = keys.load_keypair(key_dir / "r1.key_secret")
    server = keys.load_public(key_dir / "worker.key")
    with _worker_revoked(tmp_path, key_dir) as (_, front, _, joined, dropped):
        report = check_link(front, 2.0, server_public_key=server, client_keys=pair)
    folder = key_dir / keys.WORKERS_DIR
    said = report.error or ""
    assert (1, 0, "no_worker") == (joined, dropped, report.kind), said
    assert (True, True, False) == (
        f"this broker refused them within the last 90 s: their key ({server.decode()[:8]}) "
        f"is not in {folder}" in said,
        f"copy their public key (worker.key of their --keys folder) into {folder}" in said,
        "start `offload serve" in said,
    ), said


def test_a_revoked_robots_client_gives_up_a_reply_timeout_after_its_first_frame(
    tmp_path: Path, key_dir: Path, query_frames: list[tuple[float, bytes]]
) -> None:
    """r1 revoked while connected, its frames dropped unanswered: its client's try ends
    one reply timeout after the first frame, the frames sent meanwhile not pushing it
    back (before, the clock restarted at each send: it ran out only once the window of 4
    was full, a timeout after the last frame, 12 s into a robotd sweep, not 5)."""
    from offload.client import OffloadClient
    from robotd.errors import WorkerUnavailableError
    from tests.offload.conftest import H, W

    # four frames 0.6 s apart fill the window at 1.8 s; the fifth send, at 2.4 s, finds the
    # first frame's 2 s gone by. The old clock ran out at 3.8 s (1.8 + 2): the bound below
    # leaves 0.6 s for a loaded machine on either side
    timeout_s, gap_s = 2.0, 0.6
    with thread_worker(tmp_path / "p.sqlite", key_dir, insecure=False) as ep:
        c = OffloadClient(
            [ep],
            tmp_path / "spool",
            server_public_key=key_dir / "worker.key",
            client_keys=key_dir / "r1.key_secret",
            timeout_s=timeout_s,
            retries=0,
        )
        try:
            c.ping(5.0)  # connected and served
            keys.revoke_robot(key_dir, "r1")
            time.sleep(SEEN_S)
            c.start_sweep("s", "localise")
            t0 = time.monotonic()
            with pytest.raises(WorkerUnavailableError):
                for seq in range(6):
                    c.send_frame("s", seq, query_frames[seq][0], None, query_frames[seq][1], W, H)
                    time.sleep(gap_s)
            took_s = time.monotonic() - t0
        finally:
            c.close()
    assert timeout_s <= took_s < timeout_s + 1.2, took_s
