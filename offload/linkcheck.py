"""Checking the link to one worker or pool broker: a hello answered, or why not.

`check_link` pings `endpoint` with a short-lived OffloadClient of its own (retries 0, a
spool in a temporary folder removed afterwards) whose connection records ZeroMQ's monitor
events, and tells from them why no welcome came. What the robot's DEALER gets, measured
on loopback (libzmq 4.3.5, tests/robotd/test_worker_check.py, and for a worker that never
answers or refuses the hello tests/offload/test_linkcheck.py):

- nothing listening: CONNECT_DELAYED, CLOSED, CONNECT_RETRIED, again every ~0.1-0.2 s;
  never CONNECTED (a firewall that drops the SYNs: not even a retry);
- the robot's key not authorised: CONNECTED, HANDSHAKE_FAILED_AUTH (value 400, ZAP's
  status), DISCONNECTED, and ZeroMQ does not try again; a pool broker's backend, which
  authorises workers' keys only, gives the same to a robot pointed at it;
- `server_public_key` not the worker's key, or a CURVE robot and an insecure worker (or
  the other way round): CONNECTED, HANDSHAKE_FAILED_NO_DETAIL (now and then
  HANDSHAKE_FAILED_PROTOCOL, a mechanism mismatch), DISCONNECTED, CONNECT_RETRIED, again;
  the NO_DETAIL's value is EPIPE (the worker closed the connection, having read it);
- a forwarder that accepts and closes at once, its far end down (an SSH tunnel, socat,
  docker-proxy, a TCP proxy): the same, but its values ECONNRESET now and then (closed
  unread: a reset), which a worker never gives; so one reset says no worker is there, and
  a close alone lists the keys and such a forwarder (`handshake_failed`);
- a port that accepts and never speaks ZMTP (a worker SIGSTOPped: the kernel accepts for
  it; a forwarder or tunnel whose far path passes nothing on, a Wi-Fi dead zone), or a
  slow link still in its handshake (about four round trips for CURVE): CONNECTED alone;
- a worker or broker that completes the handshake but does not answer: CONNECTED,
  HANDSHAKE_SUCCEEDED;
- a worker of another protocol version answers the hello `bad_version` (an older one in
  its own version, which the codec reads all the same): `refused`, naming both versions;
- a pool broker with no worker joined answers the hello `no_worker` (`no_worker`), its
  message saying whether workers were refused lately (their key revoked) or none tried;
  a pool broker with workers passes the hello on to one, whose welcome it sends on with
  the pool's workers (`pool`);
- a host name that does not resolve (a typo, `laptop.local` without mDNS): CONNECT_RETRIED,
  as nothing listening, so the name is looked up once the wait is over (`no_host`).

A failed handshake ends the check at once; the others wait out `timeout_s`. A reset before
any handshake is `no_handshake` (no ZeroMQ peer there), not `handshake_failed`, whose
advice is the keys.

A robot's key refused says nothing of who refused it: a worker and a pool broker's
frontend fail the handshake alike, and behind a pool the robot keys are the broker's, not
the workers'. So the endpoints that answered a check as a pool broker (a welcome with
`pool`, or `no_worker`) are remembered for the process's life (`answered_as_pool`), and an
`unauthorised` says the broker's host where one did, both hosts where none did.
"""

from __future__ import annotations

import errno
import socket
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from typing import Any, Literal
from urllib.parse import urlsplit

import zmq

from offload import keys
from offload.client import OffloadClient
from offload.connection import HANDSHAKE_FAILED
from offload.protocol import NO_WORKER_MESSAGE, PROTOCOL_VERSION
from offload.replies import UPGRADE, ProtocolMismatchError
from robotd.errors import OffloadError, WorkerUnavailableError
from robotd.words import counted

Problem = Literal[
    "no_listener",
    "no_host",
    "unauthorised",
    "handshake_failed",
    "no_handshake",
    "no_welcome",
    "no_worker",
]
RESOLVE_TIMEOUT_S = 2.0  # a name lookup that takes longer says nothing either way
Kind = Literal["ok", "refused", Problem]
# the endpoints that answered a check in this process as a pool broker (robotd checks its
# endpoints on threads of their own, robotd.workercheck)
_POOLS: set[str] = set()
_POOLS_LOCK = threading.Lock()


def answered_as_pool(endpoint: str) -> bool:
    """Whether `endpoint` answered a check of this process as a pool broker."""
    with _POOLS_LOCK:
        return endpoint in _POOLS


def _pool_answered(endpoint: str, pool: bool) -> None:
    """Remember whether `endpoint` answered as a pool broker (a worker there now: not)."""
    with _POOLS_LOCK:
        if pool:
            _POOLS.add(endpoint)
        else:
            _POOLS.discard(endpoint)


@dataclass(frozen=True)
class LinkReport:
    """What one endpoint answered: `ok` with the worker's name, its places (sorted) and
    image limit and how soon it answered (ms), or `kind` and `error` saying why not.
    `pool` is set where the endpoint is a pool broker (the worker named is the one that
    answered): its `workers_up` and their names, `workers`. `events` names the monitor
    events seen, each once, in the order first seen."""

    endpoint: str
    ok: bool
    kind: Kind
    worker: str | None = None
    places: list[str] = field(default_factory=list)
    max_image_bytes: int | None = None
    answered_ms: float | None = None
    pool: dict[str, Any] | None = None
    error: str | None = None
    events: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def check_link(
    endpoint: str,
    timeout_s: float,
    server_public_key: bytes | None = None,
    client_keys: keys.KeyPair | None = None,
    insecure: bool = False,
    **client: Any,
) -> LinkReport:
    """Ping `endpoint` and wait up to `timeout_s` for its welcome. `client` are further
    OffloadClient arguments (the heartbeats). Raises ConfigError for keys missing where not
    `insecure`, as OffloadClient does; every answer or silence of the worker is a report."""
    with (
        tempfile.TemporaryDirectory(prefix="offload-linkcheck-") as spool,
        OffloadClient(
            [endpoint],
            spool,
            server_public_key=server_public_key,
            client_keys=client_keys,
            insecure=insecure,
            retries=0,
            diagnose=True,
            **client,
        ) as c,
    ):
        t0 = time.monotonic()
        try:
            welcome = c.ping(timeout_s)
        except WorkerUnavailableError:
            refusal = c.refusal
            if refusal is not None and refusal.code == "no_worker":
                said = refusal.message
                if said == NO_WORKER_MESSAGE:  # an older broker's, which says no more
                    said += ": start `offload serve --connect` on a worker host"
                error = f"{endpoint} is a pool broker, which answered: {said}"
                _pool_answered(endpoint, True)
                return LinkReport(
                    endpoint, False, "no_worker", error=error, events=_names(c.link_events)
                )
            kind, error = diagnose(endpoint, c.link_events, timeout_s)
            unresolved = _unresolved(endpoint) if kind == "no_listener" else None
            if unresolved is not None:
                kind, error = "no_host", unresolved
            return LinkReport(endpoint, False, kind, error=error, events=_names(c.link_events))
        except ProtocolMismatchError as err:  # it speaks another protocol version
            who = f"worker {err.worker}" if err.worker else "the worker"
            peer = "another" if err.peer_version is None else err.peer_version
            error = (
                f"{who} refused: protocol version {peer} (this robotd speaks "
                f"{PROTOCOL_VERSION}): {UPGRADE}"
            )
            if err.peer_version is None:
                error += f"; it said: {err.said}"
            return LinkReport(endpoint, False, "refused", error=error, events=_names(c.link_events))
        except OffloadError as err:  # the hello refused otherwise
            return LinkReport(
                endpoint, False, "refused", error=str(err), events=_names(c.link_events)
            )
        _pool_answered(endpoint, welcome.pool is not None)
        return LinkReport(
            endpoint,
            True,
            "ok",
            worker=welcome.worker,
            places=sorted(welcome.places),
            max_image_bytes=welcome.max_image_bytes,
            answered_ms=round((time.monotonic() - t0) * 1000, 1),
            pool=None if welcome.pool is None else welcome.pool.model_dump(),
            events=_names(c.link_events),
        )


def diagnose(
    endpoint: str, events: list[tuple[zmq.Event, int]], timeout_s: float
) -> tuple[Problem, str]:
    """Why no welcome came from `endpoint`, from its connection's monitor `events`: the
    kind and a sentence naming the endpoint and what to check."""
    seen = {e for e, _ in events}
    failed = [(e, v) for e, v in events if e & HANDSHAKE_FAILED]
    if zmq.EVENT_HANDSHAKE_FAILED_AUTH in seen:
        status = next(v for e, v in failed if e == zmq.EVENT_HANDSHAKE_FAILED_AUTH)
        return "unauthorised", (
            f"{endpoint} refused this robot's key at the CURVE handshake (ZAP status "
            f"{status}): {_authorise(endpoint)}"
        )
    protocol = any(e == zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL for e, _ in failed)
    if not protocol and any(v == errno.ECONNRESET for _, v in failed):
        return "no_handshake", (
            f"{endpoint} accepted the TCP connection and reset it before any ZeroMQ "
            "handshake: not a worker, which closes a connection whose keys it cannot read "
            "rather than reset it, but a forwarder (an SSH tunnel, socat, docker-proxy) "
            "whose far end is down, or another program's port"
        )
    if protocol:
        return "handshake_failed", (
            f"the handshake with {endpoint} failed (HANDSHAKE_FAILED_PROTOCOL): one side uses "
            "CURVE and the other is insecure, or it is no ZeroMQ peer of this version"
        )
    if failed:
        return "handshake_failed", (
            f"{endpoint} closed the connection during the handshake ({_names(failed)[0]}): "
            "the worker's public key given is not that worker's (a worker closes a "
            "connection whose keys it cannot read), one side uses CURVE and the other is "
            "insecure, or a forwarder in front of it (an SSH tunnel, socat, docker-proxy) "
            "whose far end is down"
        )
    if zmq.EVENT_HANDSHAKE_SUCCEEDED in seen:
        return "no_welcome", (
            f"{endpoint} took the connection but did not answer hello within {timeout_s:g} s "
            "(a worker stuck)"
        )
    if zmq.EVENT_CONNECTED in seen:
        return "no_handshake", (
            f"{endpoint} accepted the TCP connection but no ZeroMQ handshake finished within "
            f"{timeout_s:g} s: a slow link (a CURVE handshake takes about four round trips: "
            "a longer check, robotctl worker --timeout 30, tells), a network path that "
            "passes nothing on (a Wi-Fi dead zone behind a forwarder or tunnel that accepted "
            "the connection), a worker stopped (SIGSTOP), or not an offload worker's port; "
            "not the keys, which fail a handshake at once"
        )
    tries = sum(1 for e, _ in events if e == zmq.EVENT_CONNECT_RETRIED)
    return "no_listener", (
        f"nothing accepted a TCP connection at {endpoint} within {timeout_s:g} s "
        f"({counted(tries, 'try', 'tries')}): is `offload serve` running there on that port, "
        "and does no firewall stop it?"
    )


def _authorise(endpoint: str) -> str:
    """Where and how to authorise this robot at `endpoint`, which refused its key: the
    robot keys of a pool are its broker's, so the broker's host where `endpoint` answered
    as a pool broker, else both that and a worker's (a robot cannot tell them apart)."""
    how = (
        "`offload keys add DIR NAME` there, this robot given NAME.key_secret (docs/offload.md), "
        "or, for a robot revoked, DIR/NAME.key copied back into DIR/robots/"
    )
    if answered_as_pool(endpoint):
        return (
            "it answered as a pool broker before, and a pool's robot keys are its "
            f"broker's (its workers hold none): authorise the robot on the broker's host: {how}"
        )
    return (
        "authorise the robot where this endpoint's robot keys are: on the worker's host, or, "
        "where it is a pool broker's --frontend, on the broker's host (a pool's workers hold "
        f"no robot keys): {how}; or, where it is a pool broker's --backend port, which takes "
        "workers only, give the robot its --frontend"
    )


def _unresolved(endpoint: str) -> str | None:
    """Where `endpoint`'s host name does not resolve, a sentence saying so; None where it
    does, it is no tcp:// endpoint, or the lookup takes over RESOLVE_TIMEOUT_S."""
    host = urlsplit(endpoint).hostname if endpoint.startswith("tcp://") else None
    if not host:
        return None
    lookup = ThreadPoolExecutor(1, thread_name_prefix="linkcheck-resolve")
    try:
        lookup.submit(socket.getaddrinfo, host, None).result(RESOLVE_TIMEOUT_S)
    except socket.gaierror as err:
        return (
            f"the host name {host!r} of {endpoint} does not resolve ({err.strerror}): check "
            "the name in worker.endpoints, or give the worker's IP address"
        )
    except (TimeoutError, OSError):
        pass
    finally:
        lookup.shutdown(wait=False)  # a slow lookup is left to finish on its own
    return None


def _names(events: list[tuple[zmq.Event, int]]) -> list[str]:
    names = [e.name or str(int(e)) for e, _ in events]
    return list(dict.fromkeys(n.removeprefix("EVENT_") for n in names))


__all__ = ["LinkReport", "answered_as_pool", "check_link", "diagnose"]
