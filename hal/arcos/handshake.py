"""The client side of the ARCOS handshake, over any byte transport (no serial import).

SYNC0 -> echo 0, SYNC1 -> echo 1, SYNC2 -> identity (ARCOS.md §2.2). Recovery as ARIA
and p2os do it: a SIP in reply means an earlier session is still open, so we send CLOSE
and start again; a reply out of order restarts at SYNC0. Every SYNC0 and CLOSE goes
out right after a STOP, so that a robot whose watchdog stopped it mid-motion does not take the
SYNC0 (which in an open session is a PULSE) as the packet that resumes that motion.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

from hal.arcos.commands import Cmd, encode_command
from hal.arcos.framing import Packetizer, frame
from hal.arcos.sip import SIP_TYPES, Identity, parse_identity
from robotd.errors import ProtocolError

STOP_PKT = frame(encode_command(Cmd.STOP))
CLOSE_PKT = frame(encode_command(Cmd.CLOSE))
SYNC_PKTS = [frame(bytes([n])) for n in range(3)]


class Transport(Protocol):
    def write(self, data: bytes) -> int | None: ...

    def read(self, size: int) -> bytes: ...  # returns b"" after its own short timeout


class SessionOpen(Exception):
    """The robot answered with SIPs: an earlier session is still open (CLOSE was sent)."""


def read_packet(
    t: Transport,
    pk: Packetizer,
    timeout_s: float,
    backlog: list[bytes],
    cancelled: Callable[[], bool] | None = None,
) -> bytes | None:
    """The next valid payload within `timeout_s`, or None (also as soon as `cancelled()`)."""
    deadline = time.monotonic() + timeout_s
    while not backlog:
        if time.monotonic() >= deadline or (cancelled is not None and cancelled()):
            return None
        data = t.read(256)
        if data:
            backlog.extend(pk.feed(data))
    return backlog.pop(0)


def drain(t: Transport, pk: Packetizer, quiet_s: float, max_s: float = 1.0) -> None:
    """Read and discard until nothing arrives for `quiet_s` (at most `max_s`)."""
    end = time.monotonic() + max_s
    last = time.monotonic()
    while time.monotonic() < end and time.monotonic() - last < quiet_s:
        if t.read(256):
            last = time.monotonic()
    pk.reset()


def sync(
    t: Transport,
    reply_timeout_s: float,
    deadline: float,
    tries_at_sync0: int = 2,
    cancelled: Callable[[], bool] | None = None,
) -> Identity | None:
    """Run the handshake. Returns the identity, or None when nothing answered SYNC0
    `tries_at_sync0` times in a row (wrong baud, robot off), when `deadline` passes with
    nothing answered, or as soon as `cancelled()` is true. Raises SessionOpen after
    sending CLOSE when a session was still open (the caller may need to reopen a TCP link
    and call again), and ProtocolError when `deadline` passes mid-handshake."""
    pk = Packetizer()
    backlog: list[bytes] = []
    expect = 0
    misses = 0
    while (left := deadline - time.monotonic()) > 0:
        if cancelled is not None and cancelled():
            return None
        t.write((STOP_PKT if expect == 0 else b"") + SYNC_PKTS[expect])
        payload = read_packet(t, pk, min(reply_timeout_s, left), backlog, cancelled)
        if payload is None:
            if expect == 0:
                misses += 1
                if misses >= tries_at_sync0:
                    return None
            expect = 0
            continue
        kind = payload[0]
        if kind in SIP_TYPES or kind == 0x20:
            t.write(STOP_PKT + CLOSE_PKT)
            drain(t, pk, quiet_s=0.25)
            raise SessionOpen()
        if kind == expect and expect < 2:
            expect += 1
        elif kind == 2 and expect == 2:
            return parse_identity(payload)
        else:  # out of order (or 0xFF reset): start over, as ARCOS itself does
            backlog.clear()
            expect = 0
    if expect == 0:
        return None  # nothing answered before the deadline: the same as a silent robot
    raise ProtocolError(f"handshake did not finish (stuck waiting for the SYNC{expect} reply)")
