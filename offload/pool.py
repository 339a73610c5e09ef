"""A pool of offload workers behind a sticky load balancer (zguide Paranoid Pirate).

`offload pool --frontend tcp://*:5555 --backend tcp://*:5556` runs a `Broker`: robots
connect DEALER sockets to the frontend ROUTER exactly as they would to one worker;
workers (`offload serve --connect tcp://broker:5556`, offload.pool_worker) connect
DEALER sockets to the backend ROUTER, say READY and exchange heartbeats.

Routing: the broker reads only the ``kind``, ``sweep_id`` and ``seq`` of each request's
header and pins a sweep's frames and end to one worker (the least loaded when the sweep
first appears), because a sweep's state lives in that worker's memory. A sweep is the
robot's own: with CURVE it is keyed by the robot's authenticated key (ZAP's User-Id) and
its id, here and in the worker, which is told the key as a part of its own the broker
adds (a worker trusts that part only from its broker connection: its DEALER, which
authenticated the broker as holding the worker key; never from a robot). Without CURVE
there is no identity and the key is "" (docs/offload.md). Only ids a worker
would take (`SWEEP_ID_RE`) are pinned, and at most `max_pins` (the least recently used go
first); anything else goes to any worker in turn, which answers it. A sweep counts as its
worker's load until its final or an error reply that ends it (any but ``busy`` and
``out_of_order``, after which the robot goes on with it there); a replayed seq 0 counts it
again. A worker whose connection is gone (a dead process:
noticed at once, the backend being ROUTER_MANDATORY) or that misses `liveness`
heartbeats (a dead host; generous by default, because a worker answers nothing while it
extracts a large frame) is dropped with its pins. The broker keeps which requests of each
pinned sweep its worker has not answered yet, and answers every sweep so left waiting
`unknown_sweep` itself when the worker is dropped: the robot replays the sweep from its
spool on another worker at once, instead of waiting out its timeout (a learn's end: a
minute). With no worker at all the broker answers `no_worker` at once, saying whether
workers tried to join and were refused (their key not in `workers/`: revoked; or their
CURVE handshake failed before any key was seen: another broker key, no CURVE), where
starting one would not help. A worker's welcome goes to the robot with what the broker
knows of the pool (`Welcome.pool`: the workers up, by name), so `robotctl worker` does not
take the one that answered for the only one.

Which workers are live, the pins, each worker's load and what it has not answered are
offload.pool_members'; this module is the broker's sockets and loop: each side's messages
read, routed and answered, the heartbeats sent and the lost workers' robots told. The
backend's frames (READY, HEARTBEAT, the `peer` part the broker adds) are
offload.protocol's; docs/protocol.md lays them out.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import structlog
import zmq

from offload.authorised import AuthorisedKeys
from offload.codec import WireError, pack, unpack_header
from offload.endpoints import check_endpoint
from offload.handshakes import RefusedHandshakes
from offload.pool_members import (
    END,
    REFUSED_RECENT_S,
    Member,
    Members,
    ident_name,
    no_worker_message,
    with_pool,
)
from offload.protocol import HEARTBEAT, SWEEP_ID_RE, Error, ErrorCode
from offload.transport import bind_socket, peer_of, server_socket, start_auth, zmq_reason
from robotd.errors import UrlError

log = structlog.get_logger("offload.pool")


def _fields(header: bytes) -> dict[str, Any]:
    """The header's map, or {} for anything else (too long, not msgpack, not a map)."""
    try:
        return unpack_header(header)
    except WireError:  # garbage: a worker will answer it with a proper error
        return {}


def _typed(obj: dict[str, Any], key: str, kind: type) -> Any:
    # `type(..) is`, not isinstance: msgpack's true and false are Python bools, which are ints
    value = obj.get(key)
    return value if type(value) is kind else None


def peek(header: bytes) -> tuple[str | None, str | None, int | None]:
    """(kind, sweep_id, seq) from a header, each None when absent or mistyped; never raises."""
    obj = _fields(header)
    return _typed(obj, "kind", str), _typed(obj, "sweep_id", str), _typed(obj, "seq", int)


def valid_sweep(sweep: str | None) -> str | None:
    """`sweep` where it is an id a worker would take (`SWEEP_ID_RE`), else None."""
    # fullmatch: the pattern's `$` alone would let a trailing newline through
    return sweep if sweep is not None and SWEEP_ID_RE.fullmatch(sweep) else None


def pinnable(kind: str | None, sweep: str | None) -> str | None:
    """The sweep id to pin a request by: a frame's or an end's, where a worker would take it."""
    return valid_sweep(sweep) if kind in ("frame", "end") else None


class Broker:
    """The pool's load balancer; `run()` until `stop` is set. See the module docstring."""

    def __init__(
        self,
        frontend: str,
        backend: str,
        keys_dir: Path | None = None,
        insecure: bool = False,
        heartbeat_s: float = 1.0,
        liveness: int = 10,
        pin_ttl_s: float = 900.0,
        max_message_bytes: int = 32 * 2**20,
        max_pins: int = 4096,
    ) -> None:
        self.frontend_addr, self.backend_addr = frontend, backend
        self.keys_dir, self.insecure = keys_dir, insecure
        self.heartbeat_s, self.liveness, self.pin_ttl_s = heartbeat_s, liveness, pin_ttl_s
        self.max_message_bytes = max_message_bytes
        self.members = Members(max_pins)  # the workers and the sweeps pinned to them
        # The bound sockets while `run` serves, None otherwise: every handler sends on
        # these, including those reached with no message in hand (a worker lost).
        self._front: zmq.SyncSocket | None = None  # robots
        self._back: zmq.SyncSocket | None = None  # workers
        self._workers: AuthorisedKeys | None = None  # the worker keys authorised (CURVE)
        # the backend's handshakes refused before a key was seen (CURVE), while serving
        self._refused_workers: RefusedHandshakes | None = None

    def run(
        self, stop: threading.Event | None = None, ready: Callable[[str, str], Any] | None = None
    ) -> None:
        """Serve until `stop`; `ready(frontend_endpoint, backend_endpoint)` once bound.
        Raises, before anything is served, UrlError or OffloadError naming an endpoint
        that cannot be bound, ConfigError naming a key file."""
        check_endpoint(self.frontend_addr, bind=True)
        check_endpoint(self.backend_addr, bind=True)
        # one fixed port for both (not `*`, any free port each): else "Address already in use"
        if self.frontend_addr == self.backend_addr and not self.frontend_addr.endswith(":*"):
            raise UrlError(
                f"the frontend and the backend are both {self.frontend_addr}: robots and "
                "workers connect to an endpoint each (--frontend, --backend)"
            )
        ctx = zmq.Context()
        auth: Any = None
        front: zmq.SyncSocket | None = None
        back: zmq.SyncSocket | None = None
        serving = False
        try:
            auth, allowed = start_auth(ctx, self.keys_dir)
            front = server_socket(ctx, zmq.ROUTER, self.keys_dir, self.insecure, "robots")
            back = server_socket(ctx, zmq.ROUTER, self.keys_dir, self.insecure, "workers")
            back.router_mandatory = True  # a send to a vanished worker raises, not vanishes
            front.maxmsgsize = self.max_message_bytes  # workers give too_large; this stops absurd
            eps = bind_socket(front, self.frontend_addr), bind_socket(back, self.backend_addr)
            self._front, self._back = front, back  # for the handlers; closed here
            self._workers = allowed.get("workers")
            log.info(
                "pool_serving", frontend=eps[0], backend=eps[1], secure=self.keys_dir is not None
            )
            serving = True
            if ready is not None:
                ready(*eps)
            self._serve(stop, allowed.get("robots"), allowed.get("workers"))
        finally:
            if serving:
                log.info("pool_stopped", workers=len(self.members))
            self._front = self._back = None
            for sock in (front, back):
                if sock is not None:
                    sock.close(linger=0)
            if auth is not None:
                auth.stop()
            ctx.term()

    def _serve(
        self,
        stop: threading.Event | None,
        robots: AuthorisedKeys | None,
        workers: AuthorisedKeys | None,
    ) -> None:
        """The loop on the bound sockets until `stop`: each side's messages, the heartbeats
        and the purge. `robots` and `workers` are the keys authorised (None: insecure)."""
        front, back = self._front, self._back
        assert front is not None and back is not None
        poller = zmq.Poller()
        poller.register(front, zmq.POLLIN)
        poller.register(back, zmq.POLLIN)
        beat_at = time.monotonic() + self.heartbeat_s
        # with CURVE: a robot or worker refused before any key check is logged
        refused = [
            RefusedHandshakes(sock, client, "broker")
            for sock, client, keys in ((front, "robot", robots), (back, "worker", workers))
            if keys is not None
        ]
        if workers is not None:
            self._refused_workers = refused[-1]
        if robots is not None:  # pins and losses name robots as `offload keys add` did
            self.members.robot_name = robots.name_of
        try:
            while stop is None or not stop.is_set():
                for authorised in (robots, workers):  # a change applied and logged at once
                    if authorised is not None:
                        authorised.look()
                events = dict(poller.poll(int(self.heartbeat_s * 1000 / 2)))
                if back in events:
                    self._recv_worker(workers)
                if front in events:
                    self._recv_client(robots)
                now = time.monotonic()
                if now >= beat_at:
                    for ident in list(self.members):
                        self._send_worker(ident, [HEARTBEAT])
                    beat_at = now + self.heartbeat_s
                self._purge(now)
                for r in refused:
                    r.drain()
        finally:
            self._refused_workers = None
            for r in refused:
                r.close()

    def _recv_worker(self, workers: AuthorisedKeys | None) -> None:
        """One message from a worker: its worker dropped where its key was revoked."""
        assert self._back is not None
        frames = self._back.recv_multipart(copy=False)
        msg = [f.bytes for f in frames]
        # ZAP checked the key at the handshake only: a worker revoked since leaves
        if workers is not None and not workers.admits(peer_of(frames[1:])):
            self._drop(msg[0], "its key was revoked")
            return
        try:
            self._from_worker(msg)
        except Exception:  # a bug; the broker goes on serving every other robot
            log.exception("worker_message_failed", parts=len(msg))

    def _recv_client(self, robots: AuthorisedKeys | None) -> None:
        """One message from a robot: unanswered where its key was revoked."""
        assert self._front is not None
        frames = self._front.recv_multipart(copy=False)
        # the robot's authenticated key, read off its message, never from it
        peer = peer_of(frames[1:]) if robots is not None else ""
        msg = [f.bytes for f in frames]
        if robots is not None and not robots.admits(peer):  # revoked: unanswered
            return
        try:
            self._from_client(msg, peer)
        except Exception:  # no robot's message may end the broker
            log.exception("client_message_failed", parts=len(msg))
            self._answer_failed(msg)

    def _from_worker(self, msg: list[bytes]) -> None:
        assert self._front is not None
        ident, *rest = msg
        m = self.members.heard(ident, self.heartbeat_s * self.liveness)
        if len(rest) == 2:  # a worker of the layout without `peer`: its answer goes through
            log.warning("worker_outdated", worker=ident_name(ident))
            self._front.send_multipart(rest)
        elif len(rest) >= 3:
            client, peer, header = rest[:3]
            reply = _fields(header)
            kind, sweep = _typed(reply, "kind", str), _typed(reply, "sweep_id", str)
            if sweep is not None:
                m.replied(
                    (peer.decode(errors="replace"), sweep),
                    kind,
                    _typed(reply, "code", str),
                    _typed(reply, "seq", int),
                )
            if kind == "welcome":
                header = with_pool(header, self.members)
            self._front.send_multipart([client, header])

    def _from_client(self, msg: list[bytes], peer: str) -> None:
        assert self._back is not None
        client, *parts = msg
        kind, sweep, seq = peek(parts[0]) if parts else (None, None, None)
        valid = pinnable(kind, sweep)
        pin = None if valid is None else (peer, valid)
        for _ in range(2):  # a second go when the chosen worker turns out to be gone
            m = self.members.choose(pin, opens=kind == "frame" and seq == 0)
            if m is None:
                # only values the strict Error model takes: the id a worker would take or none
                self._answer(client, "no_worker", self._no_worker(), valid_sweep(sweep), seq)
                return
            sent = self._send_worker(m.ident, [client, peer.encode(), *parts])
            if sent is None:  # the robot sends it again after a pause, as for a locked db
                self._answer(
                    client,
                    "busy",
                    f"worker {ident_name(m.ident)} has {self._back.sndhwm} requests "
                    "queued: send again after a pause",
                    valid_sweep(sweep),
                    seq,
                )
                return
            if sent:
                if pin is not None and kind == "end":
                    m.sent(pin, client, END)
                elif pin is not None and seq is not None:
                    m.sent(pin, client, seq)
                return

    def _no_worker(self) -> str:
        """The `no_worker` message: whether workers were refused lately, by key or at the
        CURVE handshake, and what to change (offload.pool_members)."""
        refused = self._refused_workers
        handshakes = [] if refused is None else refused.refused_within(REFUSED_RECENT_S)
        return no_worker_message(self._workers, handshakes)

    def _answer(
        self,
        client: bytes,
        code: ErrorCode,
        message: str,
        sweep: str | None = None,
        seq: int | None = None,
    ) -> None:
        assert self._front is not None
        error = Error(code=code, message=message, sweep_id=sweep, seq=seq, worker="broker")
        self._front.send_multipart([client, pack(error)], flags=zmq.NOBLOCK)

    def _answer_failed(self, msg: list[bytes]) -> None:
        """Tell the robot whose message made the broker fail, where it can be told."""
        if len(msg) < 2:
            return
        try:
            self._answer(msg[0], "internal", "the pool broker failed on this message")
        except Exception:  # the robot is gone or the socket is full: it retries on its timeout
            log.exception("client_answer_failed")

    def _send_worker(self, ident: bytes, parts: list[bytes]) -> bool | None:
        """True where sent; False where the worker is gone (EHOSTUNREACH: dropped); None
        where its queue is full (EAGAIN at ZeroMQ's high-water mark: alive but behind, as
        a robot sending far more than its window makes it), nothing sent and the worker
        kept: one robot's flood must not take a worker from every other robot."""
        assert self._back is not None
        try:
            self._back.send_multipart([ident, *parts], flags=zmq.NOBLOCK)
            return True
        except zmq.Again:
            return None
        except zmq.ZMQError as err:
            # EHOSTUNREACH (ZeroMQ's "Host unreachable") is ROUTER_MANDATORY's word for a
            # peer without a connection: here a worker whose process exited (even on this
            # host) or whose TCP link dropped, not a host off the network
            gone = err.errno == zmq.EHOSTUNREACH
            self._drop(
                ident,
                f"worker {ident_name(ident)}'s connection is gone (its process exited, or "
                "its link dropped)"
                if gone
                else f"send failed: {zmq_reason(err)}",
            )
            return False

    def _drop(self, ident: bytes, why: str) -> None:
        m = self.members.drop(ident, why)
        if m is not None:
            self._tell_lost(m, why)

    def _tell_lost(self, m: Member, why: str) -> None:
        """Answer each sweep left waiting on the lost worker `m` with `unknown_sweep`, for
        the oldest request the robot waits on (one answer a sweep: the client replays it
        whole on the first), so it replays there and then rather than on its timeout."""
        name = ident_name(m.ident)
        for (peer, sweep), w in m.waiting.items():
            frames = sorted(s for s in w.seqs if s != END)
            try:
                self._answer(
                    w.client,
                    "unknown_sweep",
                    f"worker {name} was lost before it answered: {why}; replay the sweep "
                    "from seq 0",
                    sweep,
                    frames[0] if frames else None,
                )
            except zmq.ZMQError:  # the robot is gone or its queue full: its timeout is left
                log.warning("lost_answer_failed", sweep=sweep, robot=self.members.robot_name(peer))

    def _purge(self, now: float) -> None:
        for ident in self.members.expired(now):
            self._drop(ident, "missed heartbeats")
        self.members.unpin_idle(now, self.pin_ttl_s)
