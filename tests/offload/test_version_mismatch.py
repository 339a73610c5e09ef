"""A robot and a worker of different protocol versions: the worker answers `bad_version` in
the requester's version, so an older robot reads it; this robot takes an older worker's
`bad_version` (in that worker's version) as a refusal for good, said with both versions and
never retried; the link check says `refused`; and robotd fails the job at once.

The protocol-1 worker is a real CURVE ROUTER on loopback answering every request as a worker
of version 1 did (offload.worker at d7a1f75^): an error header with ``v: 1``. The version-1
robot's reading of our reply is that version's own Error model (git show d7a1f75^)."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import threading
import time
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zmq

from offload import keys
from offload.client import OffloadClient
from offload.codec import decode, peer_version
from offload.linkcheck import check_link
from offload.protocol import PROTOCOL_VERSION
from offload.replies import ProtocolMismatchError
from robotd.inprocess import InProcess
from robotd.robotctl import _worker_line
from robotd.settings import load_settings
from robotd.stack import Stack
from tests.offload.conftest import H, W, request, robot, thread_worker

pytestmark = pytest.mark.timeout(120)
ROOT = Path(__file__).resolve().parents[2]
V1_COMMIT = "d7a1f75^"  # the last commit of protocol version 1
UPGRADE = "upgrade robotd and the workers together (docs/offload.md, Upgrading)"


def _v1_protocol() -> types.ModuleType:
    """offload/protocol.py as it was at protocol version 1, loaded from git."""
    try:
        src = subprocess.run(
            ["git", "show", f"{V1_COMMIT}:offload/protocol.py"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
            timeout=30,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as err:
        pytest.skip(f"no git history for {V1_COMMIT} here: {err}")
    mod = sys.modules.setdefault("protocol_v1", types.ModuleType("protocol_v1"))
    exec(compile(src, "protocol_v1.py", "exec"), mod.__dict__)
    return mod


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A keys folder (offload keys init): the worker's pair and an authorised robot."""
    d = tmp_path_factory.mktemp("keys") / "keys"
    keys.init_keys(d)
    return d


@pytest.fixture(scope="module")
def worker(tmp_path_factory: pytest.TempPathFactory, lab: Path) -> Iterator[str]:
    """A real CURVE worker in a thread (an empty database: no vision needed here)."""
    db = tmp_path_factory.mktemp("db") / "db.sqlite"
    with thread_worker(db, keys_dir=lab, insecure=False) as ep:
        yield ep


@contextlib.contextmanager
def v1_worker(key_dir: Path) -> Iterator[tuple[str, list[int]]]:
    """A worker of protocol version 1, as a CURVE ROUTER on 127.0.0.1 serving `key_dir`'s
    worker key: every request is answered with the error it gave a version-2 header.
    Yields its endpoint and the number of requests it got (one item, counted up)."""
    ctx = zmq.Context()
    sock = ctx.socket(zmq.ROUTER)
    sock.linger = 0
    pair = keys.load_keypair(key_dir / "worker.key_secret")
    sock.curve_secretkey, sock.curve_publickey, sock.curve_server = (
        pair.secret,
        pair.public,
        True,
    )  # no ZAP handler: every robot key is taken
    port = sock.bind_to_random_port("tcp://127.0.0.1")
    got, stop = [0], threading.Event()
    said = {
        "v": 1,
        "kind": "error",
        "code": "bad_version",
        "message": "protocol version 2, this side speaks 1",
        "sweep_id": None,
        "seq": None,
        "expected_seq": None,
        "worker": "old-laptop",
    }
    reply = msgpack.packb(said, use_bin_type=True)

    def serve() -> None:
        while not stop.is_set():
            if sock.poll(50):
                ident, *_ = sock.recv_multipart()
                got[0] += 1
                sock.send_multipart([ident, reply])

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        yield f"tcp://127.0.0.1:{port}", got
    finally:
        stop.set()
        t.join(5)
        sock.close(linger=0)
        ctx.term()


def _client(ep: str, key_dir: Path, spool: Path, **kw: Any) -> OffloadClient:
    return OffloadClient(
        [ep],
        spool,
        server_public_key=key_dir / "worker.key",
        client_keys=key_dir / "robot.key_secret",
        **kw,
    )


def _mismatch(ep: str) -> str:
    return f"the worker at {ep} speaks protocol 1, this robotd {PROTOCOL_VERSION}: {UPGRADE}"


def test_a_real_worker_answers_a_v1_hello_in_v1(worker: str, lab: Path) -> None:
    """A version-1 hello is answered `bad_version` in a header of version 1 that version
    1's own Error model reads, naming both versions."""
    v1 = _v1_protocol()
    with robot(worker, lab, "robot") as s:
        reply = request(s, [msgpack.packb({"v": 1, "kind": "hello", "client": "old"})], 5.0)
    assert reply is not None and 1 == len(reply)
    err = v1.Error.model_validate(msgpack.unpackb(reply[0], raw=False))
    assert (1, "bad_version", "protocol version 1, this side speaks 2") == (
        err.v,
        err.code,
        err.message,
    )


def test_a_real_worker_names_a_v1_frames_sweep_in_v1(
    worker: str, lab: Path, query_frames: list[tuple[float, bytes]]
) -> None:
    """A version-1 frame's bad_version, in version 1, names its sweep and seq."""
    v1 = _v1_protocol()
    header = {
        "v": 1,
        "kind": "frame",
        "sweep_id": "old1",
        "seq": 3,
        "mode": "localise",
        "heading_deg": 7.0,
        "width": W,
        "height": H,
        "nbytes": len(query_frames[0][1]),
    }
    with robot(worker, lab, "robot") as s:
        reply = request(s, [msgpack.packb(header), query_frames[0][1]], 5.0)
    assert reply is not None
    err = v1.Error.model_validate(msgpack.unpackb(reply[0], raw=False))
    assert (1, "bad_version", "old1", 3) == (err.v, err.code, err.sweep_id, err.seq)


def test_a_v1_workers_refusal_decodes_with_its_version() -> None:
    """The codec reads a bad_version error of version 1, its peer's version 1."""
    said = {"v": 1, "kind": "error", "code": "bad_version", "message": "m", "worker": "old"}
    msg, _ = decode([msgpack.packb(said)])
    assert ("bad_version", "old", 1) == (msg.code, msg.worker, peer_version(msg))  # type: ignore[union-attr, arg-type]


def test_a_frame_to_a_v1_worker_fails_at_once_and_is_not_retried(
    lab: Path, tmp_path: Path, query_frames: list[tuple[float, bytes]]
) -> None:
    """A sweep's first frame to a version-1 worker fails the sweep at once with both
    versions and what to do; the worker got that frame once (no resend, no reconnect)."""
    with v1_worker(lab) as (ep, got), _client(ep, lab, tmp_path / "spool", timeout_s=1.0) as c:
        c.start_sweep("s1", "localise")
        t0 = time.monotonic()
        c.send_frame("s1", 0, 7.0, None, query_frames[0][1], W, H)
        with pytest.raises(ProtocolMismatchError) as caught:
            c.decision_for("s1", 0, timeout_s=10.0)
        took_s = time.monotonic() - t0
        time.sleep(1.5)  # past the reply timeout: a retry would have come by now
    assert (_mismatch(ep), 1, True) == (str(caught.value), got[0], took_s < 1.0), took_s


def test_a_ping_to_a_v1_worker_raises_the_mismatch(lab: Path, tmp_path: Path) -> None:
    """A hello answered by a version-1 worker raises the mismatch, not a wait."""
    with (
        v1_worker(lab) as (ep, got),
        _client(ep, lab, tmp_path / "spool") as c,
        pytest.raises(ProtocolMismatchError) as caught,
    ):
        c.ping(timeout_s=5.0)
    assert (_mismatch(ep), 1) == (str(caught.value), got[0])


def test_linkcheck_says_refused_with_both_versions(lab: Path) -> None:
    """The link check of a version-1 worker: `refused`, both versions, what to do, and no
    word of the keys."""
    with v1_worker(lab) as (ep, _):
        t0 = time.monotonic()
        report = check_link(
            ep,
            5.0,
            server_public_key=keys.load_public(lab / "worker.key"),
            client_keys=keys.load_keypair(lab / "robot.key_secret"),
        )
        took_s = time.monotonic() - t0
    want = (
        f"worker old-laptop refused: protocol version 1 (this robotd speaks {PROTOCOL_VERSION})"
        f": {UPGRADE}"
    )
    assert (False, "refused", want, True) == (report.ok, report.kind, report.error, took_s < 2)


def test_robotd_fails_the_job_at_once_and_robotctl_worker_names_both(
    tmp_path: Path, lab: Path
) -> None:
    """A real robotd on the sim base whose worker speaks version 1: the localise job fails
    within seconds with the mismatch (no wait for the worker, no keys hint), and the line
    `robotctl worker` prints says `refused` with both versions."""
    with v1_worker(lab) as (ep, got):
        cfg = Stack(tmp_path).robotd_config(
            "r",
            "sim://",
            "sim://?robot=sim",
            ep,
            worker={
                "server_public_key": str(lab / "worker.key"),
                "client_key": str(lab / "robot.key_secret"),
            },
            sweep={"settle_s": 0.0},
        )
        rp = InProcess(load_settings(cfg), "sim://?world=demo&place=kitchen&speed=8&seed=5")
        try:
            t0 = time.monotonic()
            job = rp.run("localise")
            took_s = time.monotonic() - t0
            requests = got[0]
            check = rp.daemon.handle({"cmd": "worker", "timeout_s": 3.0})
        finally:
            rp.close()
    assert ("failed", _mismatch(ep), True, 1) == (job.state, job.error, took_s < 5, requests), (
        took_s
    )
    line = _worker_line(check["endpoints"][0])
    assert line.startswith(
        f"{ep}: FAILED (refused): worker old-laptop refused: protocol version 1 "
        f"(this robotd speaks {PROTOCOL_VERSION})"
    ), line
