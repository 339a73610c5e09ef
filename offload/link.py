"""The robot-side client's link to its workers: one connection (offload.connection) at a
time, CURVE or not, moved round the client's endpoints when a try fails.

The client (offload.client) decides when to move on, on a reply timeout or a dropped
connection, and what to send again then (not while a handshake is under way with the one
endpoint there is: a new connection would start it over, `handshaking_s`); this holds
what each new connection needs (the keys, the heartbeats, whether to diagnose) and which
endpoint is current, and sends without ever blocking.
"""

from __future__ import annotations

import os

import structlog
import zmq

from offload import keys
from offload.connection import Connection
from offload.endpoints import check_endpoint
from robotd.errors import ConfigError, UrlError

log = structlog.get_logger("offload.client")


class Link:
    """A connection to one of `endpoints` (not empty) at a time, the first once `open`.

    Secure unless `insecure`: `server_public_key` (Z85 bytes or a path to ``worker.key``)
    and `client_keys` (a `keys.KeyPair` or a path to ``robot.key_secret``) are loaded here,
    ConfigError where one is missing or bytes are not a Z85 key; each endpoint must be
    tcp://HOST:PORT or ipc://PATH (ConfigError naming it); `heartbeat_ivl_s` must be > 0
    and below `heartbeat_timeout_s` (ConfigError). `diagnose` as for
    offload.connection.Connection.
    """

    def __init__(
        self,
        endpoints: list[str],
        server_public_key: bytes | str | os.PathLike[str] | None,
        client_keys: keys.KeyPair | str | os.PathLike[str] | None,
        insecure: bool,
        heartbeat_ivl_s: float,
        heartbeat_timeout_s: float,
        diagnose: bool,
    ) -> None:
        for url in endpoints:
            try:
                check_endpoint(url, bind=False)
            except UrlError as err:
                # ZeroMQ says only "Invalid argument" here, and connects port 99999 as 34463
                raise ConfigError(f"offload client: {err}") from err
        if not 0 < heartbeat_ivl_s < heartbeat_timeout_s:
            raise ConfigError(
                f"offload client: heartbeat_ivl_s ({heartbeat_ivl_s:g}) must be > 0 and "
                f"heartbeat_timeout_s ({heartbeat_timeout_s:g}) must exceed it"
            )
        self._server_key: bytes | None = None
        self._client_keys: keys.KeyPair | None = None
        if not insecure:
            if server_public_key is None or client_keys is None:
                raise ConfigError(
                    "offload client: give server_public_key and client_keys "
                    "(offload keys init), or insecure=True"
                )
            self._server_key = (
                _z85_key(server_public_key)
                if isinstance(server_public_key, bytes)
                else keys.load_public(server_public_key)
            )
            self._client_keys = (
                client_keys
                if isinstance(client_keys, keys.KeyPair)
                else keys.load_keypair(client_keys)
            )
        self.endpoints = endpoints
        self.heartbeat_ivl_s, self.heartbeat_timeout_s = heartbeat_ivl_s, heartbeat_timeout_s
        self._diagnose = diagnose
        self._ep = 0
        # Opened by `open`, not here: a client whose spool folder cannot be made (after
        # these checks) leaves no context behind.
        self._ctx: zmq.SyncContext | None = None
        self._conn: Connection | None = None

    def open(self) -> None:
        """Connect to the current endpoint, in a ZeroMQ context of the link's own."""
        self._ctx = zmq.Context()
        self._connect()

    @property
    def conn(self) -> Connection:
        """The current connection (AssertionError once closed)."""
        assert self._conn is not None, "the link is closed"
        return self._conn

    @property
    def closed(self) -> bool:
        """Whether `close` was called (or `open` not yet)."""
        return self._conn is None

    @property
    def endpoint(self) -> str:
        """The endpoint currently connected to."""
        return self.endpoints[self._ep]

    @property
    def up(self) -> bool:
        """Whether the current connection's handshake succeeded and it has not dropped."""
        return self._conn is not None and self._conn.up

    @property
    def handshaking_s(self) -> float | None:
        """How long the current connection's handshake has been under way (s): its TCP
        connection accepted, no handshake done yet; None otherwise."""
        return None if self._conn is None else self._conn.handshaking_s

    @property
    def handshake_took_s(self) -> float | None:
        """How long the current connection's last handshake that succeeded took (s)."""
        return None if self._conn is None else self._conn.handshake_took_s

    @property
    def one_endpoint(self) -> bool:
        """Whether `fail_over` would connect to the endpoint it leaves (one endpoint)."""
        return len(set(self.endpoints)) == 1

    @property
    def events(self) -> list[tuple[zmq.Event, int]]:
        """The current connection's monitor events (recorded only with `diagnose`)."""
        return [] if self._conn is None else list(self._conn.events)

    def fail_over(self) -> str:
        """Close the current connection (linger 0: what was queued on it is dropped) and
        connect to the next endpoint, round to the first after the last; returns the
        endpoint left."""
        old = self.endpoint
        self.conn.close()
        self._ep = (self._ep + 1) % len(self.endpoints)
        self._connect()
        return old

    def send(self, parts: list[bytes]) -> None:
        """Send without blocking. A DEALER with no connection to queue on blocks a send for
        ever: ZeroMQ does not reconnect after a worker refused this robot's key at the
        handshake (not authorised, or revoked), and robotd's job would hang there. What
        cannot be queued counts as sent and lost: its reply timeout reconnects (a try), as
        for a message a worker never answered."""
        try:
            self.conn.sock.send_multipart(parts, flags=zmq.NOBLOCK, copy=False)
        except zmq.Again:
            log.warning("no_connection_to_send_on", endpoint=self.endpoint)

    def close(self) -> None:
        """Close the connection (linger 0) and the context. Safe to call twice."""
        if self._conn is not None:
            self._conn.close()
            self._conn = None
            assert self._ctx is not None
            self._ctx.term()

    def _connect(self) -> None:
        assert self._ctx is not None
        self._conn = Connection(
            self._ctx,
            self.endpoint,
            self._client_keys,
            self._server_key,
            self.heartbeat_ivl_s,
            self.heartbeat_timeout_s,
            self._diagnose,
        )


def _z85_key(key: bytes) -> bytes:
    """`key` where it is a CURVE public key in Z85 (40 characters); ConfigError otherwise,
    where ZeroMQ would say only "Invalid argument" (a path given as bytes, a binary key)."""
    if not keys.is_z85_key(key):
        raise ConfigError(
            f"offload client: server_public_key {key[:60]!r} is not a Z85 public key (40 "
            "characters): give the bytes keys.load_public returns, or the path to worker.key"
        )
    return key
