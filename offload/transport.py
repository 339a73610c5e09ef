"""The worker's sockets: binding and connecting with errors that name the endpoint, the
CURVE server socket and its ZAP handler, and `offload serve --bind`'s loop that puts an
offload.worker.Worker behind a ROUTER (offload.pool_worker puts one behind a pool broker). With
CURVE the loop serves a message only while its sender's key is authorised
(offload.authorised): a robot revoked while connected gets no more answers; its lines name
each robot by the NAME of its robots/NAME.key (`AuthorisedKeys.name_of`)."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog
import zmq
from zmq.auth.thread import ThreadAuthenticator

from offload import keys
from offload.authorised import AuthorisedKeys, start_authenticator
from offload.codec import MAX_HEADER_BYTES
from offload.endpoints import check_endpoint
from offload.handshakes import RefusedHandshakes
from robotd.errors import ConfigError, OffloadError, UrlError

if TYPE_CHECKING:
    from offload.worker import Worker

log = structlog.get_logger("offload.worker")
# how often a serving loop looks for a stored learn's reply while one is being stored
LEARN_POLL_MS = 20


def bind_socket(sock: zmq.SyncSocket, url: str) -> str:
    """Bind `sock` at `url` (checked first, `check_endpoint`); returns the endpoint bound
    (the port chosen for ``*``). Raises UrlError, or OffloadError naming the endpoint and
    why it could not be bound (a port in use, an address not this host's)."""
    check_endpoint(url, bind=True)
    try:
        sock.bind(url)
    except zmq.ZMQError as err:
        raise OffloadError(f"cannot bind {url}: {zmq_reason(err)}") from err
    return str(sock.getsockopt_string(zmq.LAST_ENDPOINT))


def connect_socket(sock: zmq.SyncSocket, url: str) -> None:
    """Connect `sock` to `url` (checked first); UrlError naming it where ZeroMQ refuses."""
    check_endpoint(url, bind=False)
    try:
        sock.connect(url)
    except zmq.ZMQError as err:
        raise UrlError(f"cannot connect to {url}: {zmq_reason(err)}") from err


def zmq_reason(err: zmq.ZMQError) -> str:
    """Why ZeroMQ refused, without the address pyzmq adds to its message."""
    return str(err) if err.errno is None else str(zmq.strerror(err.errno))


def peer_of(parts: list[zmq.Frame]) -> str:
    """The sender of a message received on a CURVE server socket: the User-Id the ZAP
    handler gave its connection, which pyzmq's authenticator sets to the client's public
    key (z85). "" where there is none (no CURVE, or no part to read it from)."""
    if not parts:
        return ""
    try:
        return str(parts[0].get("User-Id") or "")
    except zmq.ZMQError:  # no metadata: a plain connection
        return ""


def max_message_bytes(max_image_bytes: int) -> int:
    """The largest message a worker's socket takes: frames a little over the image limit
    get a too_large reply; a peer sending something absurd is cut off by ZeroMQ before
    the whole message is held in memory."""
    return 4 * max_image_bytes + MAX_HEADER_BYTES


def server_socket(
    ctx: zmq.SyncContext, kind: int, keys_dir: Path | None, insecure: bool, domain: str = "robots"
) -> zmq.SyncSocket:
    """A socket that is a CURVE server for `keys_dir`, or plain only when `insecure`.
    The keys are read before the socket is made: a socket left open by a bad key file
    would block the context's term() for ever (a worker that never exits)."""
    if keys_dir is None and not insecure:
        raise ConfigError(
            "no --keys DIR given: pass --keys (see `offload keys init`) or "
            "--insecure to serve unauthenticated robots"
        )
    pair = keys.load_keypair(keys_dir / "worker") if keys_dir is not None else None
    sock = ctx.socket(kind)
    sock.linger = 0
    if pair is not None:
        keys.make_server(sock, pair, domain)
    return sock


def start_auth(
    ctx: zmq.SyncContext, keys_dir: Path | None
) -> tuple[ThreadAuthenticator | None, dict[str, AuthorisedKeys]]:
    """The ZAP handler for a CURVE server and the keys it authorises by domain ("robots",
    "workers"), for the serving loops to check each sender by; (None, {}) when insecure."""
    if keys_dir is None:
        return None, {}
    return start_authenticator(
        ctx, {"robots": keys_dir / keys.ROBOTS_DIR, "workers": keys_dir / keys.WORKERS_DIR}
    )


@contextlib.contextmanager
def router(
    bind: str, keys_dir: Path | None, insecure: bool, max_message_bytes: int
) -> Iterator[tuple[zmq.SyncSocket, AuthorisedKeys | None]]:
    """A ROUTER bound at `bind`, a CURVE server for `keys_dir` (plain only when
    `insecure`), closed with its context on exit; yielded with the robots' keys it
    authorises (None when insecure) for `serve_on`. Raises, before anything is served,
    UrlError or OffloadError naming the endpoint, ConfigError naming a key file."""
    check_endpoint(bind, bind=True)
    ctx = zmq.Context()
    auth, sock = None, None
    try:
        auth, allowed = start_auth(ctx, keys_dir)
        sock = server_socket(ctx, zmq.ROUTER, keys_dir, insecure)
        sock.maxmsgsize = max_message_bytes
        bind_socket(sock, bind)
        yield sock, allowed.get("robots")
    finally:
        if sock is not None:
            sock.close(linger=0)
        if auth is not None:
            auth.stop()
        ctx.term()


def serve_bind(
    worker: Worker,
    bind: str,
    keys_dir: Path | None = None,
    insecure: bool = False,
    stop: threading.Event | None = None,
    ready: Any = None,
) -> None:
    """Serve `worker` on a ROUTER bound at `bind` until `stop` is set.

    `ready`, if given, is called with the bound endpoint (useful with port ``*``).
    """
    most = max_message_bytes(worker.max_image_bytes)
    with router(bind, keys_dir, insecure, most) as (sock, robots):
        serve_on(worker, sock, robots, stop, ready)


def serve_on(
    worker: Worker,
    sock: zmq.SyncSocket,
    robots: AuthorisedKeys | None,
    stop: threading.Event | None = None,
    ready: Any = None,
) -> None:
    """Serve `worker` on the bound ROUTER `sock` (`router`) until `stop` is set, with
    CURVE only the messages of robots `robots` authorises now (None: insecure, all);
    `ready`, if given, is called with the bound endpoint."""
    endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
    refused = None if robots is None else RefusedHandshakes(sock, "robot", "worker")
    if robots is not None:  # the sweeps' lines name robots as `offload keys add` did
        worker.sweeps.robot_name = robots.name_of
    try:
        log.info(
            "serving",
            endpoint=endpoint,
            worker=worker.name,
            secure=robots is not None,
            places=len(worker.db.places()),
        )
        if ready is not None:
            ready(endpoint)
        # learns are stored on a thread of their own: the loop answers frames meanwhile
        worker.start_learner()
        while stop is None or not stop.is_set():
            if robots is not None:
                robots.look()
            # wake up to notice `stop`, and often while a learn is stored to answer it
            if sock.poll(LEARN_POLL_MS if worker.learning else 200):
                ident, *parts = sock.recv_multipart(copy=False)
                # with CURVE the sweep is the robot's own: keyed by the key ZAP authenticated
                peer = peer_of(parts) if robots is not None else ""
                # ZAP checked the key at the handshake only: one revoked since goes unanswered
                if robots is None or robots.admits(peer):
                    reply = worker.handle([p.bytes for p in parts], peer, route=ident.bytes)
                    if reply is not None:
                        sock.send_multipart([ident.bytes, reply])
            for route, reply in worker.finished():
                sock.send_multipart([route, reply])
            if refused is not None:
                refused.drain()
    finally:
        if refused is not None:
            refused.close()
        # a learn being stored is finished and answered before the socket closes
        for route, reply in worker.stop_learner():
            sock.send_multipart([route, reply], flags=zmq.NOBLOCK)
        log.info("stopped", worker=worker.name)
