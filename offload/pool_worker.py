"""A worker serving a pool broker: the Paranoid Pirate worker (zguide `ppworker.py`).

`offload serve --connect tcp://broker:5556` runs `serve_connect`: the worker's DEALER
connects to the broker's backend ROUTER (offload.pool), says READY, answers each request
the broker forwards with `Worker.handle` and exchanges heartbeats; a broker silent for
`liveness` beats is connected to again, with exponential backoff. The frames are
offload.protocol's (READY, HEARTBEAT) and docs/protocol.md's "Pool backend".

The broker tells the worker each request's robot by its CURVE key (the `peer` part); the
worker's lines name it by the robots/NAME.key files of its own --keys folder where it has
them (a copy of the broker's), else by the key's first characters.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import structlog
import zmq

from offload import keys
from offload.authorised import KeyNames
from offload.codec import pack
from offload.endpoints import check_endpoint
from offload.protocol import HEARTBEAT, READY, Error
from offload.transport import LEARN_POLL_MS, connect_socket
from offload.worker import Worker

log = structlog.get_logger("offload.pool")


def serve_connect(
    worker: Worker,
    connect: str,
    keys_dir: Path | None = None,
    insecure: bool = False,
    stop: threading.Event | None = None,
    heartbeat_s: float = 1.0,
    liveness: int = 3,
    backoff_s: tuple[float, float] = (1.0, 32.0),
) -> None:
    """Serve `worker` to a pool broker at `connect` (Paranoid Pirate worker) until `stop`.

    Reconnects with exponential backoff (`backoff_s` = first, max) when the broker misses
    `liveness` heartbeats. With `keys_dir` the worker authenticates with
    ``worker.key_secret`` and accepts only a broker holding the worker key. Raises
    UrlError naming `connect` where it is no endpoint to connect to.
    """
    check_endpoint(connect, bind=False)
    if keys_dir is not None:  # names only: the broker authorised the robots
        worker.sweeps.robot_name = KeyNames(keys_dir / keys.ROBOTS_DIR).name_of
    ctx = zmq.Context()

    def open_socket() -> zmq.SyncSocket:
        sock = ctx.socket(zmq.DEALER)
        sock.linger = 0
        sock.identity = worker.name.encode()
        if keys_dir is not None:
            pair = keys.load_keypair(keys_dir / "worker")
            keys.make_client(sock, pair, pair.public)
        elif not insecure:
            sock.close()
            from robotd.errors import ConfigError

            raise ConfigError("no --keys DIR given: pass --keys or --insecure")
        connect_socket(sock, connect)
        _to_broker(sock, [READY])
        return sock

    sock = open_socket()
    log.info("pool_worker", broker=connect, worker=worker.name, secure=keys_dir is not None)
    delay = backoff_s[0]
    heard = time.monotonic()  # the broker's last message; silent for `liveness` beats: gone
    beat_at = time.monotonic() + heartbeat_s
    # learns are stored on a thread of their own: the loop answers frames meanwhile
    worker.start_learner()
    try:
        while stop is None or not stop.is_set():
            wait_s = LEARN_POLL_MS / 1000 if worker.learning else heartbeat_s
            if sock.poll(int(wait_s * 1000)):
                parts = sock.recv_multipart()
                heard, delay = time.monotonic(), backoff_s[0]
                if len(parts) >= 3:
                    # the peer part is the broker's word: this socket authenticated the
                    # broker as holding the worker key (a robot cannot speak on it)
                    client, peer, *req = parts
                    route = (client, peer)
                    reply = worker.handle(req, peer.decode(errors="replace"), route=route)
                    if reply is not None:
                        _to_broker(sock, [client, peer, reply])
                elif len(parts) == 2:  # a broker of the layout without `peer`
                    _to_broker(sock, [parts[0], _outdated_broker(worker)])
            for (client, peer), reply in worker.finished():
                _to_broker(sock, [client, peer, reply])
            if time.monotonic() - heard > heartbeat_s * liveness:
                log.warning("broker_silent", broker=connect, retry_in_s=delay)
                if stop is not None and stop.wait(delay):
                    break
                if stop is None:
                    time.sleep(delay)
                delay = min(delay * 2, backoff_s[1])
                sock.close(linger=0)
                sock = open_socket()
                heard = time.monotonic()
            if time.monotonic() >= beat_at:
                _to_broker(sock, [HEARTBEAT])
                beat_at = time.monotonic() + heartbeat_s
    finally:
        # a learn being stored is finished and answered before the socket closes, and the
        # worker beats meanwhile: a broker dropping it would send its robot elsewhere
        def beat() -> None:
            _to_broker(sock, [HEARTBEAT])

        for (client, peer), reply in worker.stop_learner(tick=beat, tick_s=heartbeat_s):
            _to_broker(sock, [client, peer, reply])
        sock.close(linger=0)
        ctx.term()
        log.info("stopped", worker=worker.name)


def _to_broker(sock: zmq.SyncSocket, parts: list[bytes]) -> None:
    """Send without blocking: a DEALER with no connection (the broker refused this
    worker's key at the handshake, or is gone) would block a send for ever, and with it
    the worker's stop (SIGTERM) and its reconnecting. What cannot be sent is dropped: the
    broker's silence then reopens the socket, and a lost reply's robot replays its sweep."""
    try:
        sock.send_multipart(parts, flags=zmq.NOBLOCK)
    except zmq.Again:
        log.debug("broker_unreachable", parts=len(parts))  # broker_silent says it


def _outdated_broker(worker: Worker) -> bytes:
    """The answer to a request from a broker that adds no `peer` part (module docstring)."""
    log.error("broker_outdated", worker=worker.name)
    error = Error(
        code="internal",
        message="the pool broker sends no robot key to its workers: upgrade `offload pool` "
        "to the workers' version",
        worker=worker.name,
    )
    return pack(error)
