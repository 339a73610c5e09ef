"""Sweeps of different robots are apart: with CURVE a sweep is keyed by the robot's
authenticated key and its sweep_id, on a worker and through a pool broker, so a robot that
knows another's sweep_id can neither add to, end nor read that sweep."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zmq

from offload import keys
from offload.codec import pack
from offload.pool_worker import serve_connect
from offload.protocol import End
from offload.worker import Worker
from tests.offload.conftest import frame_parts, robot, secure_pool, thread_worker


@pytest.fixture
def key_dir(tmp_path: Path) -> Path:
    """Keys for the worker and two robots, `robot` and `other`."""
    keys.init_keys(tmp_path / "keys", ("robot", "other"))
    return tmp_path / "keys"


@contextlib.contextmanager
def served(how: str, db: Path, key_dir: Path) -> Iterator[str]:
    """The frontend of a secure worker (`direct`) or of a secure pool with one worker."""
    if how == "direct":
        with thread_worker(db, key_dir, insecure=False) as ep:
            yield ep
    else:
        with secure_pool(db, key_dir) as (_, ep):
            yield ep


def ask(sock: zmq.Socket, parts: list[bytes], timeout_s: float = 10.0) -> dict[str, Any]:
    """Send parts; the reply header as a dict (bounded: a missing reply fails the test)."""
    sock.send_multipart(parts)
    assert sock.poll(int(timeout_s * 1000)), "no reply"
    return dict(msgpack.unpackb(sock.recv_multipart()[0]))


def frame(sweep: str, seq: int, shot: tuple[float, bytes]) -> list[bytes]:
    return frame_parts(sweep, seq, shot)


def end(sweep: str, frame_count: int) -> list[bytes]:
    return [pack(End(sweep_id=sweep, frame_count=frame_count))]


def kind(reply: dict[str, Any]) -> str:
    return str(reply.get("code", reply["kind"]))


HOW = ["direct", "pool"]


@pytest.mark.parametrize("how", HOW)
def test_another_robot_cannot_add_a_frame(
    how: str, db_copy: Path, key_dir: Path, query_frames: list
) -> None:
    """Frame 1 of robot A's sweep id sent by robot B is answered unknown_sweep."""
    with (
        served(how, db_copy, key_dir) as ep,
        robot(ep, key_dir, "robot") as a,
        robot(ep, key_dir, "other") as b,
    ):
        ask(a, frame("s", 0, query_frames[0]))
        got = kind(ask(b, frame("s", 1, query_frames[1])))
    assert "unknown_sweep" == got


@pytest.mark.parametrize("how", HOW)
def test_another_robot_cannot_end_a_sweep(
    how: str, db_copy: Path, key_dir: Path, query_frames: list
) -> None:
    """Robot B's end of robot A's sweep id is unknown_sweep; A's own end then ends it."""
    with (
        served(how, db_copy, key_dir) as ep,
        robot(ep, key_dir, "robot") as a,
        robot(ep, key_dir, "other") as b,
    ):
        ask(a, frame("s", 0, query_frames[0]))
        theirs = ask(b, end("s", 1))
        ours = ask(a, end("s", 1))
    assert (("unknown_sweep", "sweep s is not held here: replay it from seq 0"), "final") == (
        (kind(theirs), theirs["message"]),
        kind(ours),
    )


@pytest.mark.parametrize("how", HOW)
def test_the_same_id_from_two_robots_is_two_sweeps(
    how: str, db_copy: Path, key_dir: Path, query_frames: list
) -> None:
    """Robots A and B both opening sweep `s` each get a sweep of their own frames only."""
    with (
        served(how, db_copy, key_dir) as ep,
        robot(ep, key_dir, "robot") as a,
        robot(ep, key_dir, "other") as b,
    ):
        ask(a, frame("s", 0, query_frames[0]))
        ask(a, frame("s", 1, query_frames[1]))
        first_b = ask(b, frame("s", 0, query_frames[2]))
        counts = [ask(a, end("s", 2))["frame_count"], ask(b, end("s", 1))["frame_count"]]
    assert (("decision", 1), [2, 1]) == ((kind(first_b), first_b["frame_count"]), counts)


@pytest.mark.parametrize("how", HOW)
def test_a_new_socket_with_the_same_key_resumes_the_sweep(
    how: str, db_copy: Path, key_dir: Path, query_frames: list
) -> None:
    """robotd restarted (a new connection, the same key) goes on with its sweep."""
    with served(how, db_copy, key_dir) as ep:
        with robot(ep, key_dir, "robot") as a:
            ask(a, frame("s", 0, query_frames[0]))
        with robot(ep, key_dir, "robot") as again:
            second = ask(again, frame("s", 1, query_frames[1]))
            final = ask(again, end("s", 2))
    assert (("decision", 2), ("final", 2)) == (
        (kind(second), second["frame_count"]),
        (kind(final), final["frame_count"]),
    )


def test_a_robot_cannot_claim_a_peer_to_a_worker(
    db_copy: Path, key_dir: Path, query_frames: list
) -> None:
    """A robot that puts another's key in front of its request to a bound worker is
    refused bad_message: only a broker connection may name the robot it forwards for."""
    other = keys.load_keypair(key_dir / "other.key_secret").public
    with (
        thread_worker(db_copy, key_dir, insecure=False) as ep,
        robot(ep, key_dir, "robot") as a,
        robot(ep, key_dir, "other") as b,
    ):
        ask(b, frame("s", 0, query_frames[0]))
        got = kind(ask(a, [other, *frame("s", 1, query_frames[1])]))
    assert "bad_message" == got


def test_the_broker_pins_per_robot(db_copy: Path, key_dir: Path, query_frames: list) -> None:
    """The broker's pin table holds one pin per robot for one sweep id used by two."""
    ka = keys.load_keypair(key_dir / "robot.key_secret").public.decode()
    kb = keys.load_keypair(key_dir / "other.key_secret").public.decode()
    with (
        secure_pool(db_copy, key_dir) as (broker, ep),
        robot(ep, key_dir, "robot") as a,
        robot(ep, key_dir, "other") as b,
    ):
        ask(a, frame("s", 0, query_frames[0]))
        ask(b, frame("s", 0, query_frames[0]))
        pins = set(broker.members.pins)
    assert {(ka, "s"), (kb, "s")} == pins


def test_a_worker_tells_a_broker_of_the_old_layout_to_upgrade(db_copy: Path) -> None:
    """A request from a broker that adds no peer part is answered with an error saying so."""
    from offload.protocol import READY

    stop = threading.Event()
    ctx = zmq.Context()
    back = ctx.socket(zmq.ROUTER)
    back.linger = 0
    port = back.bind_to_random_port("tcp://127.0.0.1")

    def work() -> None:
        w = Worker(db_copy)  # SQLite wants its own thread
        try:
            serve_connect(w, f"tcp://127.0.0.1:{port}", insecure=True, stop=stop, heartbeat_s=0.2)
        finally:
            w.close()

    t = threading.Thread(target=work, daemon=True)
    t.start()
    try:
        assert back.poll(20_000), "the worker did not say READY"
        ident, ready = back.recv_multipart()
        back.send_multipart([ident, b"robot-1", pack(End(sweep_id="s", frame_count=1))])
        reply: list[bytes] = []
        deadline = time.monotonic() + 10
        while len(reply) != 3 and time.monotonic() < deadline:  # skip its heartbeats
            if back.poll(500):
                reply = back.recv_multipart()
    finally:
        stop.set()
        t.join(10)
        back.close(linger=0)
        ctx.term()
    header = msgpack.unpackb(reply[2])
    assert (READY, b"robot-1", "internal", True) == (
        ready,
        reply[1],
        header["code"],
        "upgrade `offload pool`" in header["message"],
    )
