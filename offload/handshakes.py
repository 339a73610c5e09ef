"""CURVE handshakes a secure worker or pool broker refuses before any key is checked, logged.

A robot with no CURVE (robotd's `worker.insecure = true`) or with another worker's public
key fails its handshake inside ZeroMQ, before the ZAP handler that logs a key it does not
know (offload.authorised). ZeroMQ then tells no one but the socket's monitor, and the
robot only times out: without this the worker's log said nothing of it. The monitor gives
no peer address (its endpoint is the bound one), so the log says what kind of client it
was and what to change. A client without CURVE may close before the server has read
its greeting (it sees the mismatch too): ZeroMQ then reports a handshake broken off, with
no detail, and that is logged as such a client, or one that gave up on a server that could
not answer (a worker stopped with SIGSTOP, as a lab's user walk found: its robot had
CURVE). A refused client reconnects every 0.1 s, so each kind is logged at once and then
at most every QUIET_S, with how many were refused in between. When each kind was last
refused is kept (`refused_within`): a pool broker's `no_worker` says from it that workers
run and fail their handshake, where starting one would not help (offload.pool_members).
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable

import structlog
import zmq
from zmq.utils.monitor import recv_monitor_message

log = structlog.get_logger("offload.handshakes")
QUIET_S = 60.0

# the protocol errors a client's settings cause, and what the lab changes
_NO_CURVE = (
    "a {client} connected without CURVE (started insecure: robotd's worker.insecure, "
    "offload serve --connect --insecure); give it the keys, or run this {server} "
    "--insecure too"
)
_WHY: dict[int, tuple[str, str]] = {
    zmq.PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH: ("no_curve", _NO_CURVE),
    zmq.PROTOCOL_ERROR_ZMTP_CRYPTOGRAPHIC: (
        "wrong_server_key",
        "a {client} connected with another server key than this {server}'s: give it this "
        "{server}'s public key ({key_setting})",
    ),
}
# where each kind of client is given its server's public key
_KEY_SETTING = {
    "robot": "worker.key: robotd's worker.server_public_key",
    "worker": "the broker's worker.key in the worker's --keys folder; and the worker's own "
    "public key in this broker's workers/ folder",
}
_BROKEN_OFF = (
    "handshake_broken_off",
    "a {client} closed its connection during the handshake: one "
    + _NO_CURVE.removeprefix("a {client} connected ")
    + "; or one that gave up waiting while this {server} could not answer (stopped, SIGSTOP,"
    " or too busy), which then connects again; or a port check",
)


class RefusedHandshakes:
    """The handshakes bound socket `sock` refuses, logged by `drain` (call it in the serve
    loop). `client` and `server` name the two sides in the log ("robot", "worker")."""

    def __init__(
        self,
        sock: zmq.SyncSocket,
        client: str,
        server: str,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._sock = sock
        self._mon = sock.get_monitor_socket(
            zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
        )
        self._client, self._server, self._clock = client, server, clock
        self._logged_at: dict[str, float] = {}
        self._since: Counter[str] = Counter()
        self._last: dict[str, float] = {}  # kind -> when last refused (`clock`)

    def drain(self) -> None:
        """Log the refusals the monitor holds (at once; then each kind once a QUIET_S)."""
        while self._mon.poll(0):
            event = recv_monitor_message(self._mon)
            code = int(event["value"])  # a protocol error's code; errno for no detail
            if event["event"] == zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL:
                kind, why = _BROKEN_OFF
            else:
                kind, why = _WHY.get(code, ("protocol_error", "a {client}'s handshake failed"))
            self._since[kind] += 1
            now = self._clock()
            self._last[kind] = now
            if now - self._logged_at.get(kind, -math.inf) < QUIET_S:
                continue
            log.warning(
                f"{self._client}_handshake_refused",
                reason=kind,
                code=hex(code),
                endpoint=event["endpoint"].decode(errors="replace"),
                refused=self._since.pop(kind),
                consequence=why.format(
                    client=self._client, server=self._server, key_setting=_KEY_SETTING[self._client]
                )
                + f"; logged again at most every {QUIET_S:g} s",
            )
            self._logged_at[kind] = now

    def refused_within(self, window_s: float) -> list[str]:
        """The kinds of refusal (`no_curve`, `wrong_server_key`, `handshake_broken_off`,
        `protocol_error`) seen in the last `window_s` seconds, the most recent first; the
        monitor drained first."""
        self.drain()
        since = self._clock() - window_s
        recent = [(at, kind) for kind, at in self._last.items() if at >= since]
        return [kind for _, kind in sorted(recent, reverse=True)]

    def close(self) -> None:
        self._sock.disable_monitor()
        self._mon.close(linger=0)
