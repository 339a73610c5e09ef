"""A robot's connection to one worker or pool broker: its DEALER socket and a monitor that
says when an established connection dropped.

ZeroMQ hides a dropped connection (the DEALER reconnects by itself) and the requests that
were on it are lost: without being told, the client would wait out its timeout (a learn's
end: a minute in robotd) before sending them again. The monitor's DISCONNECTED after a
HANDSHAKE_SUCCEEDED is a worker or broker process gone (killed, restarted by systemd) or
its host's connection reset; a handshake that never succeeds (a key the worker does not
hold, nothing listening) is not counted, so it still fails by the timeout and the
`retries` budget as before.

A network that goes silent instead (a Wi-Fi link lost, a route gone: no reset ever comes)
is found by ZeroMQ's own heartbeats: the DEALER pings every `heartbeat_ivl_s` and closes
the connection when no traffic came for `heartbeat_timeout_s` after a ping, which the
monitor reports as a drop: a silent link is dropped at most `heartbeat_ivl_s` +
`heartbeat_timeout_s` after its last traffic. The worker's ZeroMQ I/O thread answers the
pings, so a worker busy storing a learn for a minute still answers them; without them a
robot waiting on a learn's end would wait out that minute first.

A connection made with `diagnose` (offload.linkcheck's, never a sweep's) also records how
its handshakes went, and `handshake_failed` ends a ping at once (see offload.linkcheck for
the events each failure gives). A sweep's connection leaves them unwatched: a retry's
monitor message every ~0.15 s would queue up unread while robotd waits between tries, and
a full monitor queue drops events, the HANDSHAKE_SUCCEEDED its timeouts wait for among them.
A sweep's connection does watch CONNECTED (once per TCP connection accepted, never per
retry), so that the client can tell a handshake under way (`handshaking_s`: a slow link
takes about four round trips for a CURVE handshake) from nothing accepted; a reply, which
only a handshake done lets through, counts as one succeeded where its event was lost.
"""

from __future__ import annotations

import time

import zmq
from zmq.utils.monitor import recv_monitor_message

from offload import keys

_WATCHED = zmq.EVENT_CONNECTED | zmq.EVENT_HANDSHAKE_SUCCEEDED | zmq.EVENT_DISCONNECTED
HANDSHAKE_FAILED = (
    zmq.EVENT_HANDSHAKE_FAILED_AUTH
    | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
    | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
)
_DIAGNOSED = _WATCHED | zmq.EVENT_CONNECT_RETRIED | HANDSHAKE_FAILED
MAX_EVENTS = 1000  # a diagnosing connection's record: a 60 s check's retries (~7/s) fit


class Connection:
    """A DEALER (linger 0) connected to `endpoint`, CURVE where `client_keys` are given,
    pinging every `heartbeat_ivl_s` and dropping a link silent `heartbeat_timeout_s` after
    a ping (both > 0: ZeroMQ takes 0 as no heartbeats). With `diagnose`, `events` records
    the monitor's (event, value) pairs, the first MAX_EVENTS of them."""

    def __init__(
        self,
        ctx: zmq.SyncContext,
        endpoint: str,
        client_keys: keys.KeyPair | None,
        server_key: bytes | None,
        heartbeat_ivl_s: float,
        heartbeat_timeout_s: float,
        diagnose: bool = False,
    ) -> None:
        self.sock = ctx.socket(zmq.DEALER)
        self.sock.linger = 0
        # whole ms, at least 1: a value rounded down to 0 would turn the heartbeats off
        self.sock.heartbeat_ivl = max(1, round(heartbeat_ivl_s * 1000))
        self.sock.heartbeat_timeout = max(1, round(heartbeat_timeout_s * 1000))
        if client_keys is not None and server_key is not None:
            keys.make_client(self.sock, client_keys, server_key)
        self._monitor = self.sock.get_monitor_socket(_DIAGNOSED if diagnose else _WATCHED)
        self._diagnose = diagnose
        self.events: list[tuple[zmq.Event, int]] = []
        self.sock.connect(endpoint)
        self._poller = zmq.Poller()
        self._poller.register(self.sock, zmq.POLLIN)
        self._poller.register(self._monitor, zmq.POLLIN)
        self.up = False  # a handshake succeeded and its connection has not dropped since
        # when (time.monotonic) the current TCP connection was accepted, while its handshake
        # is under way; how long the last handshake that succeeded took (s)
        self._accepted_at: float | None = None
        self.handshake_took_s: float | None = None

    def wait(self, timeout_ms: int) -> tuple[bool, bool]:
        """Wait up to `timeout_ms` for a reply or a connection event: (a reply is waiting,
        an established connection dropped)."""
        events = dict(self._poller.poll(timeout_ms))
        dropped = False
        if self._monitor in events:
            while self._monitor.poll(0):
                msg = recv_monitor_message(self._monitor)
                event = msg["event"]
                if self._diagnose and len(self.events) < MAX_EVENTS:
                    self.events.append((zmq.Event(event), int(msg["value"])))
                if event == zmq.EVENT_CONNECTED and not self.up:
                    self._accepted_at = time.monotonic()
                elif event == zmq.EVENT_HANDSHAKE_SUCCEEDED:
                    self._succeeded()
                elif event & HANDSHAKE_FAILED:
                    self._accepted_at = None
                elif event == zmq.EVENT_DISCONNECTED:
                    self._accepted_at = None
                    if self.up:
                        self.up, dropped = False, True
        replied = self.sock in events
        if replied and not self.up:
            self._succeeded()  # its HANDSHAKE_SUCCEEDED dropped by a full monitor queue
        return replied, dropped

    def _succeeded(self) -> None:
        if self._accepted_at is not None:
            self.handshake_took_s = time.monotonic() - self._accepted_at
        self.up, self._accepted_at = True, None

    @property
    def handshaking_s(self) -> float | None:
        """How long the handshake of the TCP connection accepted has been under way (s);
        None where no connection is accepted, or its handshake is over."""
        at = self._accepted_at
        return None if at is None else time.monotonic() - at

    @property
    def handshake_failed(self) -> bool:
        """Whether a handshake failed (seen only with `diagnose`)."""
        return any(e & HANDSHAKE_FAILED for e, _ in self.events)

    def close(self) -> None:
        self.sock.disable_monitor()
        self._monitor.close(linger=0)
        self.sock.close(linger=0)
