"""A link whose CURVE handshake is slow, one that accepts and passes nothing on (a Wi-Fi
dead zone behind a forwarder), one that accepts and resets (a forwarder whose far end is
down), and a worker stopped (SIGSTOP) at a sweep's end: real workers and real TCP
forwarders on loopback, the client's tries and the link check's words about each."""

from __future__ import annotations

import contextlib
import signal
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from offload import keys
from offload.client import OffloadClient
from offload.linkcheck import check_link
from robotd.errors import WorkerUnavailableError
from tests.offload.conftest import H, W, free_port, kill, spawn, thread_worker, wait_welcome

pytestmark = pytest.mark.timeout(60)


class Forwarder:
    """A TCP forwarder on 127.0.0.1 to `upstream`: each chunk passed on `delay_s` late
    (a slow link), or, with `upstream` None, every connection accepted and what comes read
    and dropped (a dead path behind it); `reset` resets each connection at once instead
    (a forwarder whose far end is down)."""

    def __init__(self, upstream: int | None, delay_s: float = 0.0, reset: bool = False) -> None:
        self.upstream, self.delay_s, self.reset = upstream, delay_s, reset
        self._listen = socket.create_server(("127.0.0.1", 0))
        self._listen.settimeout(0.1)
        self.endpoint = f"tcp://127.0.0.1:{self._listen.getsockname()[1]}"
        self._stop = threading.Event()
        self._socks: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                down, _ = self._listen.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self._socks.append(down)
            if self.reset:
                down.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\1\0\0\0\0\0\0\0")
                down.close()
                continue
            if self.upstream is None:
                threading.Thread(target=self._pump, args=(down, None), daemon=True).start()
                continue
            up = socket.create_connection(("127.0.0.1", self.upstream), timeout=5)
            self._socks.append(up)
            for a, b in ((down, up), (up, down)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket | None) -> None:
        src.settimeout(0.1)
        while not self._stop.is_set():
            try:
                data = src.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                break
            if dst is not None:
                # sent from a timer: the next chunk is read meanwhile, as a link holds both
                threading.Timer(self.delay_s, self._send, (dst, data)).start()
        if dst is not None:
            threading.Timer(self.delay_s, self._shut, (dst,)).start()

    @staticmethod
    def _send(dst: socket.socket, data: bytes) -> None:
        with contextlib.suppress(OSError):
            dst.sendall(data)

    @staticmethod
    def _shut(dst: socket.socket) -> None:
        with contextlib.suppress(OSError):
            dst.shutdown(socket.SHUT_WR)

    def close(self) -> None:
        self._stop.set()
        self._listen.close()
        for s in self._socks:
            with contextlib.suppress(OSError):
                s.close()

    def __enter__(self) -> Forwarder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@pytest.fixture
def key_dir(tmp_path: Path) -> Path:
    keys.init_keys(tmp_path / "keys")
    return tmp_path / "keys"


@pytest.fixture
def secure_worker(db_copy: Path, key_dir: Path) -> Iterator[int]:
    """A CURVE worker in a thread; yields its port."""
    with thread_worker(db_copy, key_dir, insecure=False) as ep:
        yield int(ep.rsplit(":", 1)[1])


def _client(ep: str, key_dir: Path, spool: Path, **kw: object) -> OffloadClient:
    return OffloadClient(
        [ep],
        spool,
        server_public_key=key_dir / "worker.key",
        client_keys=key_dir / "robot.key_secret",
        **kw,  # type: ignore[arg-type]
    )


def test_a_handshake_slower_than_the_reply_timeout_is_not_cut(
    secure_worker: int, key_dir: Path, tmp_path: Path, query_frames: list
) -> None:
    """A 0.8 s round trip makes the CURVE handshake take about 3 s, three reply timeouts of
    1 s: the client counts the tries but keeps the connection, and the sweep is answered
    (before: each try cut the handshake and started it over, for ever)."""
    with (
        Forwarder(secure_worker, delay_s=0.4) as fw,
        _client(fw.endpoint, key_dir, tmp_path / "spool", timeout_s=1.0, retries=5) as c,
    ):
        c.start_sweep("s", "localise")
        h, jpeg = query_frames[0]
        c.send_frame("s", 0, h, None, jpeg, W, H)
        answer = c.decision_for("s", 0, 30)
        took_s = c._link.handshake_took_s  # what the test is about
    assert answer is not None
    assert took_s is not None and took_s > 1.0, took_s


def test_a_dead_path_behind_a_forwarder_is_not_blamed_on_the_keys(
    key_dir: Path, tmp_path: Path, query_frames: list
) -> None:
    """A forwarder that accepts and passes nothing on (a Wi-Fi dead zone): the tries end by
    the reply timeout (0.5 s each, not longer), and the error says the handshake was under
    way and what that can be, and nothing of the keys."""
    with (
        Forwarder(None) as fw,
        _client(fw.endpoint, key_dir, tmp_path / "spool", timeout_s=0.5, retries=2) as c,
    ):
        c.start_sweep("s", "localise")
        h, jpeg = query_frames[0]
        t0 = time.monotonic()
        with pytest.raises(WorkerUnavailableError) as got:
            c.send_frame("s", 0, h, None, jpeg, W, H)
            c.decision_for("s", 0, 10)
        took_s = time.monotonic() - t0
    err = str(got.value)
    assert "its ZeroMQ handshake was still under way" in err, err
    assert "Wi-Fi dead zone" in err and "hold this robot's key" not in err, err
    assert 1.4 < took_s < 3.0, took_s


def test_the_link_check_of_a_dead_path_lists_what_it_can_be() -> None:
    """The link check over a forwarder passing nothing on: no_handshake, naming a slow
    link and a dead path among the possibilities, and saying it is not the keys."""
    with Forwarder(None) as fw:
        report = check_link(fw.endpoint, 0.5, insecure=True)
    assert (False, "no_handshake") == (report.ok, report.kind), report
    assert "a slow link" in (report.error or "") and "Wi-Fi dead zone" in (report.error or "")
    assert "not the keys" in (report.error or ""), report.error


def test_the_link_check_of_a_forwarder_that_resets_does_not_blame_the_keys(
    key_dir: Path,
) -> None:
    """A forwarder that accepts and resets at once (its far end down): no_handshake at once,
    saying a forwarder whose far end is down, no key advice (before: handshake_failed, the
    worker's key)."""
    with Forwarder(None, reset=True) as fw:
        t0 = time.monotonic()
        report = check_link(
            fw.endpoint,
            2.0,
            keys.load_public(key_dir / "worker.key"),
            keys.load_keypair(key_dir / "robot.key_secret"),
        )
        took_s = time.monotonic() - t0
    assert (False, "no_handshake") == (report.ok, report.kind), report
    assert "whose far end is down" in (report.error or ""), report.error
    assert "public key given" not in (report.error or ""), report.error
    assert took_s < 1.5, took_s


def test_the_link_check_of_a_wrong_worker_key_still_names_the_key(
    secure_worker: int, tmp_path: Path
) -> None:
    """A real worker given a key that is not its own closes the connection (no reset):
    handshake_failed, the key named first."""
    other = keys.init_keys(tmp_path / "other")
    assert other
    report = check_link(
        f"tcp://127.0.0.1:{secure_worker}",
        2.0,
        keys.load_public(tmp_path / "other" / "worker.key"),
        keys.load_keypair(tmp_path / "other" / "robot.key_secret"),
    )
    assert (False, "handshake_failed") == (report.ok, report.kind), report
    assert "the worker's public key given is not that worker's" in (report.error or "")


def test_a_worker_stopped_at_the_end_gets_the_reply_timeout_a_try(
    db_copy: Path, tmp_path: Path, query_frames: list
) -> None:
    """A real worker SIGSTOPped as a sweep's end (its own timeout 30 s) is sent: the link
    is dropped by heartbeats, and each try after, its connection accepted by the kernel and
    never handshaken, ends by the 1 s reply timeout, not the end's 30 s."""
    ep = f"tcp://127.0.0.1:{free_port()}"
    proc = spawn(["serve", "--db", str(db_copy), "--bind", ep, "--insecure"], tmp_path / "w.log")
    try:
        wait_welcome(ep)
        with OffloadClient(
            [ep],
            tmp_path / "spool",
            insecure=True,
            timeout_s=1.0,
            retries=3,
            heartbeat_ivl_s=0.2,
            heartbeat_timeout_s=1.0,
        ) as c:
            c.start_sweep("s", "localise")
            h, jpeg = query_frames[0]
            c.send_frame("s", 0, h, None, jpeg, W, H)
            assert c.decision_for("s", 0, 30) is not None
            proc.send_signal(signal.SIGSTOP)
            t0 = time.monotonic()
            with pytest.raises(WorkerUnavailableError) as got:
                c.end_sweep("s", timeout_s=30)
            took_s = time.monotonic() - t0
    finally:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGCONT)
        kill(proc)
    # heartbeats 1.2 s, then three tries of 1 s on a connection accepted but not handshaken
    assert took_s < 7.0, took_s
    assert "its ZeroMQ handshake was still under way" in str(got.value), got.value


def test_status_tells_a_handshake_under_way_from_a_worker_gone_quiet(
    key_dir: Path, tmp_path: Path, query_frames: list
) -> None:
    """While the connection's handshake is under way (a dead path behind a forwarder) the
    client's `waiting` gives its seconds, and status's line says no answer could have come
    and that it is not the keys, rather than a worker that does not answer."""
    from robotd.status_view import worker_quiet

    with (
        Forwarder(None) as fw,
        _client(fw.endpoint, key_dir, tmp_path / "spool", timeout_s=5.0, retries=1) as c,
    ):
        c.start_sweep("s", "localise")
        h, jpeg = query_frames[0]
        c.send_frame("s", 0, h, None, jpeg, W, H)
        c.decision_for("s", 0, 2.5)  # no answer: the handshake never ends
        u = c.waiting()
    assert u is not None and u["handshake_s"] is not None and u["handshake_s"] >= 2.0, u
    line = worker_quiet(u)
    assert "CURVE handshake under way for" in line and "not the keys" in line, line
