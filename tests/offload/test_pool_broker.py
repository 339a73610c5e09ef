"""The pool broker against messages a robot should not send: it keeps serving, pins only
sweeps a worker would take, holds a bounded pin table, and counts a sweep as load only
until the worker has ended it."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zmq

from offload.codec import encode, pack
from offload.pool import Broker, peek
from offload.protocol import End, Frame, Hello
from tests.offload.conftest import (
    H,
    W,
    broker_thread,
    dealer,
    free_port,
    joined_worker,
    kill,
    spawn,
)

WORKER = b"w1"


@contextlib.contextmanager
def pool(db: Path, max_pins: int = 4096) -> Iterator[tuple[Broker, str]]:
    """A broker in a thread with one real Worker (w1) joined; yields it and its frontend."""
    with broker_thread() as (broker, front, back):
        broker.members.max_pins = max_pins
        with joined_worker(broker, back, db, name=WORKER.decode()):
            yield broker, front


def ask(sock: zmq.Socket, parts: list[bytes], timeout_s: float = 3.0) -> dict[str, Any] | None:
    """Send parts; the reply header as a dict, or None if none came within timeout_s."""
    sock.send_multipart(parts)
    if not sock.poll(int(timeout_s * 1000)):
        return None
    return msgpack.unpackb(sock.recv_multipart()[0])


def frame(sweep: str, seq: int, jpeg: bytes, heading_deg: float = 0.0) -> list[bytes]:
    f = Frame(
        sweep_id=sweep,
        seq=seq,
        mode="localise",
        heading_deg=heading_deg,
        width=W,
        height=H,
        nbytes=len(jpeg),
    )
    return encode(f, jpeg)


def code(reply: dict[str, Any] | None) -> str | None:
    return None if reply is None else reply.get("code", reply.get("kind"))


BOOL_SEQ = msgpack.packb({"v": 2, "kind": "frame", "sweep_id": "s", "seq": True})


def test_peek_takes_no_bool_for_a_seq() -> None:
    """peek reads a msgpack true as no seq, not as the int 1."""
    assert ("frame", "s", None) == peek(BOOL_SEQ)


def test_pool_process_answers_a_bool_seq_and_keeps_serving(tmp_path: Path) -> None:
    """A real `offload pool` with no worker answers a frame whose seq is true, then a hello."""
    front = f"tcp://127.0.0.1:{free_port()}"
    back = f"tcp://127.0.0.1:{free_port()}"
    proc = spawn(
        ["pool", "--frontend", front, "--backend", back, "--insecure"], tmp_path / "pool.log"
    )
    try:
        with dealer(front) as s:
            deadline = time.monotonic() + 20
            first = None
            while first is None and time.monotonic() < deadline:
                first = ask(s, [pack(Hello())], timeout_s=0.5)
            got = [code(first), code(ask(s, [BOOL_SEQ])), code(ask(s, [pack(Hello())]))]
        alive = proc.poll() is None
    finally:
        kill(proc)
    assert (["no_worker"] * 3, True) == (got, alive)


def test_a_message_the_broker_fails_on_is_answered_and_it_keeps_serving(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A client message the broker's own code fails on gets `internal`; the next is served."""
    calls: list[int] = []
    with broker_thread() as (broker, front, _):
        real = broker.members.choose

        def fail_once(*a: Any, **kw: Any) -> Any:
            calls.append(1)
            if len(calls) == 1:
                raise RuntimeError("a bug in the broker")
            return real(*a, **kw)

        monkeypatch.setattr(broker.members, "choose", fail_once)
        with dealer(front) as s:
            got = [code(ask(s, [pack(Hello())])), code(ask(s, [pack(Hello())]))]
    assert ["internal", "no_worker"] == got


def test_an_unknown_kind_is_not_pinned(db_copy: Path) -> None:
    """A message of a kind no worker takes is answered and leaves no pin, whatever its id."""
    with pool(db_copy) as (broker, front), dealer(front) as s:
        reply = ask(s, [msgpack.packb({"v": 2, "kind": "nonsense", "sweep_id": "abc"})])
        pins = dict(broker.members.pins)
    assert ("bad_message", {}) == (code(reply), pins)


def test_an_id_no_worker_takes_is_not_pinned(db_copy: Path) -> None:
    """An end whose sweep id breaks the id rule (too long) is answered and leaves no pin."""
    bad = msgpack.packb({"v": 2, "kind": "end", "sweep_id": "x" * 5000, "frame_count": 1})
    with pool(db_copy) as (broker, front), dealer(front) as s:
        reply = ask(s, [bad])
        pins = dict(broker.members.pins)
    assert ("bad_message", {}) == (code(reply), pins)


def test_the_pin_table_keeps_the_most_recent_sweeps(db_copy: Path) -> None:
    """With max_pins 3, five sweeps leave the last three pinned."""
    with pool(db_copy, max_pins=3) as (broker, front), dealer(front) as s:
        codes = [code(ask(s, [pack(End(sweep_id=f"s{i}", frame_count=1))])) for i in range(5)]
        pins = list(broker.members.pins)
    assert (["unknown_sweep"] * 5, [("", "s2"), ("", "s3"), ("", "s4")]) == (codes, pins)


def test_unknown_sweep_releases_the_load(db_copy: Path) -> None:
    """A sweep the worker answers unknown_sweep for no longer counts as its load."""
    with pool(db_copy) as (broker, front), dealer(front) as s:
        reply = ask(s, [pack(End(sweep_id="gone", frame_count=3))])
        load = set(broker.members[WORKER].sweeps)
    assert ("unknown_sweep", set()) == (code(reply), load)


def test_an_error_to_an_end_releases_the_load(
    db_copy: Path, query_frames: list[tuple[float, bytes]]
) -> None:
    """A sweep whose end is refused (sweep_conflict) no longer counts as its worker's load."""
    h, jpeg = query_frames[0]
    with pool(db_copy) as (broker, front), dealer(front) as s:
        first = ask(s, frame("q", 0, jpeg, h), timeout_s=4)
        during = set(broker.members[WORKER].sweeps)
        reply = ask(s, [pack(End(sweep_id="q", frame_count=0))])
        after = set(broker.members[WORKER].sweeps)
    assert ("decision", {("", "q")}, "sweep_conflict", set()) == (
        code(first),
        during,
        code(reply),
        after,
    )


def test_out_of_order_to_an_end_keeps_the_load(
    db_copy: Path, query_frames: list[tuple[float, bytes]]
) -> None:
    """An end sent before all its frames (out_of_order: the robot goes on) stays load."""
    h, jpeg = query_frames[0]
    with pool(db_copy) as (broker, front), dealer(front) as s:
        ask(s, frame("q", 0, jpeg, h), timeout_s=4)
        reply = ask(s, [pack(End(sweep_id="q", frame_count=2))])
        load = set(broker.members[WORKER].sweeps)
    assert ("out_of_order", {("", "q")}) == (code(reply), load)


def test_an_answered_request_leaves_nothing_waiting(
    db_copy: Path, query_frames: list[tuple[float, bytes]]
) -> None:
    """The broker forgets a request once its worker answered it, and a sweep once ended."""
    h, jpeg = query_frames[0]
    with pool(db_copy) as (broker, front), dealer(front) as s:
        first = ask(s, frame("q", 0, jpeg, h), timeout_s=4)
        after_frame = dict(broker.members[WORKER].waiting)
        final = ask(s, [pack(End(sweep_id="q", frame_count=1))], timeout_s=4)
        after_end = dict(broker.members[WORKER].waiting)
    assert ("decision", {}, "final", {}) == (code(first), after_frame, code(final), after_end)


@contextlib.contextmanager
def raw_worker(liveness: int) -> Iterator[tuple[Broker, str, zmq.Socket]]:
    """A broker in a thread (heartbeats every 0.1 s) with a raw DEALER "raw" joined as
    its one worker, which does only what the test makes it do; yields the broker, its
    frontend and that socket."""
    with (
        broker_thread(heartbeat_s=0.1, liveness=liveness) as (broker, front, back),
        dealer(back, setup=lambda d: setattr(d, "identity", b"raw")) as raw,
    ):
        raw.send(b"\x01")  # READY
        deadline = time.monotonic() + 5
        while b"raw" not in broker.members and time.monotonic() < deadline:
            time.sleep(0.01)
        yield broker, front, raw


def test_a_silent_worker_s_robot_is_told_to_replay(query_frames: list[tuple[float, bytes]]) -> None:
    """A worker that takes a frame and then falls silent (its host gone: no reply, no
    heartbeat) is dropped after `liveness` beats, and the broker itself answers the frame
    it left waiting with `unknown_sweep`, so the robot replays at once."""
    h, jpeg = query_frames[0]
    with raw_worker(liveness=3) as (broker, front, mute), dealer(front) as robot:
        robot.send_multipart(frame("q", 3, jpeg, h))
        took = []
        while not took and mute.poll(3000):
            parts = mute.recv_multipart()
            took = parts if len(parts) > 2 else []  # not a heartbeat
        assert robot.poll(5000), "the robot was not told"
        reply = msgpack.unpackb(robot.recv_multipart()[0])
        left = dict(broker.members)
    assert (True, "unknown_sweep", "q", 3, "broker", {}) == (
        bool(took),
        reply["code"],
        reply["sweep_id"],
        reply["seq"],
        reply["worker"],
        left,
    )


def test_a_flooded_worker_is_kept_and_the_flood_answered_busy() -> None:
    """A robot sending far beyond its window to a worker that cannot keep up fills the
    worker's queue (ZeroMQ's high-water mark): the broker answers the overflow `busy`
    (the robot sends again after a pause) and keeps the worker, where it used to drop it
    with every other robot's sweeps."""
    end = pack(End(sweep_id="s", frame_count=1))
    codes: dict[str, int] = {}
    with raw_worker(liveness=1000) as (broker, front, _), dealer(front) as robot:
        # 32 KiB a request: the socket buffers between them fill after a few hundred; the
        # worker reads nothing
        for _ in range(4000):
            robot.send_multipart([end, bytes(32768)])
        while robot.poll(1000):
            c = str(msgpack.unpackb(robot.recv_multipart()[0])["code"])
            codes[c] = codes.get(c, 0) + 1
        kept = list(broker.members)
    assert (["busy"], True, [b"raw"]) == (list(codes), codes.get("busy", 0) > 100, kept)


def test_the_link_check_of_a_pool_with_no_worker_says_so_at_once() -> None:
    """offload.linkcheck against a broker no worker has joined: `no_worker` at once (its
    hello answered no_worker), not a timeout's `no_welcome`."""
    import time

    from offload.linkcheck import check_link
    from tests.offload.conftest import broker_thread

    with broker_thread(None) as (_, front, _):
        t0 = time.monotonic()
        report = check_link(front, 5.0, insecure=True)
        took_s = time.monotonic() - t0
    assert (False, "no_worker", True) == (report.ok, report.kind, took_s < 2.0), report


def test_a_worker_identity_is_named_as_text_or_hex() -> None:
    """Our workers name themselves (their identity is their name); a socket that set no
    identity has ZeroMQ's five binary bytes, named in hex rather than as garbled text."""
    from offload.pool_members import ident_name

    assert "laptop-4021" == ident_name(b"laptop-4021")
    assert "0x00e7c13c69" == ident_name(b"\x00\xe7\xc1\x3c\x69")


def test_a_welcome_through_a_pool_names_the_pool_and_its_workers(tmp_path: Path) -> None:
    """A hello through a broker with two workers joined: the welcome of the one that
    answered, with the pool added (2 up, both named), so the link check says it reached a
    pool, not the only worker."""
    from offload.linkcheck import check_link

    db = tmp_path / "p.sqlite"
    with (
        broker_thread() as (broker, front, back),
        joined_worker(broker, back, db, name="laptop-a"),
        joined_worker(broker, back, db, name="laptop-b"),
    ):
        deadline = time.monotonic() + 10
        while len(broker.members) < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        report = check_link(front, 5.0, insecure=True)
    want = {"workers_up": 2, "workers": ["laptop-a", "laptop-b"]}
    assert (True, want, True) == (report.ok, report.pool, report.worker in want["workers"])


def test_a_workers_own_welcome_has_no_pool_field(tmp_path: Path) -> None:
    """A worker reached directly answers a welcome without `pool` (no `pool: nil` either,
    which a robot of before pools would refuse as an unknown field), read as no pool."""
    from offload.linkcheck import check_link
    from tests.offload.conftest import thread_worker

    with thread_worker(tmp_path / "p.sqlite") as ep:
        with dealer(ep) as s:
            header = ask(s, [pack(Hello())])
        report = check_link(ep, 5.0, insecure=True)
    assert (False, True, None) == ("pool" in (header or {}), report.ok, report.pool), header


def test_the_link_check_of_a_pool_no_worker_tried_says_to_start_one() -> None:
    """A broker no worker has tried to join: its `no_worker` says to start one."""
    from offload.linkcheck import check_link

    with broker_thread(None) as (_, front, _):
        report = check_link(front, 5.0, insecure=True)
    assert (
        f"{front} is a pool broker, which answered: no offload worker has joined the pool: "
        "start `offload serve --connect` on a worker host"
    ) == report.error
