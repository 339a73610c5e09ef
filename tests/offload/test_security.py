"""CURVE: only known robots get answers, and robots only talk to the worker they know."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
import zmq
import zmq.auth

from offload import keys
from offload.cli import main
from offload.client import OffloadClient
from offload.codec import pack
from offload.pool import Broker
from offload.protocol import Hello
from robotd.errors import WorkerUnavailableError
from tests.offload.conftest import dealer, request, secure_pool, thread_worker


@pytest.fixture
def key_dir(tmp_path: Path) -> Path:
    """A fresh `offload keys init` folder."""
    keys.init_keys(tmp_path / "keys")
    return tmp_path / "keys"


def _client(ep: str, key_dir: Path, tmp_path: Path, **kw: object) -> OffloadClient:
    return OffloadClient(
        [ep],
        tmp_path / "spool",
        server_public_key=key_dir / "worker.key",
        client_keys=key_dir / "robot.key_secret",
        **kw,
    )  # type: ignore[arg-type]


def test_known_robot_is_served(db_copy: Path, key_dir: Path, tmp_path: Path) -> None:
    """A robot holding an authorised key pair and the worker's key gets a welcome."""
    with thread_worker(db_copy, key_dir, insecure=False) as ep, _client(ep, key_dir, tmp_path) as c:
        assert ["kitchen", "office"] == c.ping(timeout_s=5).places


def test_plain_client_gets_no_reply(db_copy: Path, key_dir: Path) -> None:
    """A client without CURVE never completes the handshake, so nothing comes back."""
    with thread_worker(db_copy, key_dir, insecure=False) as ep, dealer(ep) as s:
        assert request(s, [pack(Hello())], timeout_s=1.5) is None


def test_unknown_key_gets_no_reply(db_copy: Path, key_dir: Path, tmp_path: Path) -> None:
    """A robot whose public key is not in robots/ is refused by the ZAP handler."""
    _, secret = zmq.auth.create_certificates(tmp_path, "stranger")
    stranger = keys.load_keypair(secret)
    server = keys.load_public(key_dir / "worker.key")
    with (
        thread_worker(db_copy, key_dir, insecure=False) as ep,
        dealer(ep, setup=lambda s: keys.make_client(s, stranger, server)) as s,
    ):
        assert request(s, [pack(Hello())], timeout_s=1.5) is None


def test_a_robot_whose_key_is_refused_gives_up_instead_of_hanging(
    db_copy: Path, key_dir: Path, tmp_path: Path, query_frames: list
) -> None:
    """A robot key the worker refuses at the handshake: ZeroMQ does not reconnect, so the
    DEALER has nothing to queue on, and a blocking send hung robotd's job for ever. Its
    frames now count as lost: WorkerUnavailableError after its tries."""
    from tests.offload.conftest import H, W

    stranger = tmp_path / "stranger"
    keys.init_keys(stranger)
    (h, jpeg), sent = query_frames[0], threading.Event()
    with (
        thread_worker(db_copy, key_dir, insecure=False) as ep,
        OffloadClient(
            [ep],
            tmp_path / "spool",
            server_public_key=key_dir / "worker.key",
            client_keys=stranger / "robot.key_secret",
            timeout_s=0.5,
            retries=1,
        ) as c,
    ):
        c.start_sweep("s", "localise")
        time.sleep(0.5)  # the handshake refused: the connection is gone

        def sweep() -> None:
            with pytest.raises(WorkerUnavailableError):
                for seq in range(3):
                    c.send_frame("s", seq, h, None, jpeg, W, H)
                c.decision_for("s", 2, timeout_s=10)
            sent.set()

        t = threading.Thread(target=sweep, daemon=True)
        t.start()
        t.join(15)
    assert sent.is_set()


def test_robot_refuses_unknown_worker(db_copy: Path, key_dir: Path, tmp_path: Path) -> None:
    """A worker with another key cannot answer the robot: WorkerUnavailableError."""
    other = tmp_path / "other"
    keys.init_keys(other)
    with (
        thread_worker(db_copy, other, insecure=False) as ep,
        _client(ep, key_dir, tmp_path, timeout_s=0.5, retries=0) as c,
        pytest.raises(WorkerUnavailableError),
    ):
        c.ping(timeout_s=1.5)


def test_serve_without_keys_refuses_to_start(db_copy: Path) -> None:
    """Secure by default: `offload serve` without --keys or --insecure exits with an error."""
    assert 2 == main(["serve", "--db", str(db_copy), "--bind", "tcp://127.0.0.1:0"])


def test_secure_pool_serves_known_robot(db_copy: Path, key_dir: Path, tmp_path: Path) -> None:
    """Through a CURVE broker (robots in front, workers behind) a known robot is served."""
    with (
        secure_pool(db_copy, key_dir, heartbeat_s=0.3) as (_, ep),
        _client(ep, key_dir, tmp_path) as c,
    ):
        places = c.ping(timeout_s=5).places
    assert ["kitchen", "office"] == places


def test_pool_refuses_unknown_worker(key_dir: Path, tmp_path: Path) -> None:
    """A process that knows the (public) worker key but not its secret cannot join a pool."""
    from offload.protocol import READY

    stop, eps = threading.Event(), []
    broker = Broker("tcp://127.0.0.1:*", "tcp://127.0.0.1:*", key_dir, heartbeat_s=0.3)
    t = threading.Thread(
        target=broker.run, args=(stop, lambda f, b: eps.extend([f, b])), daemon=True
    )
    t.start()
    while len(eps) < 2:
        time.sleep(0.02)
    _, secret = zmq.auth.create_certificates(tmp_path, "rogue")
    rogue = keys.load_keypair(secret)
    server = keys.load_public(key_dir / "worker.key")
    try:
        with dealer(eps[1], setup=lambda s: keys.make_client(s, rogue, server)) as s:
            s.send(READY)
            time.sleep(1.0)  # several broker heartbeats: a member would have been added
            joined = len(broker.members)
    finally:
        stop.set()
        t.join(5)
    assert 0 == joined
