"""The pool broker's workers: who is live, which sweeps are pinned to whom, what is owed.

`Members` maps each live worker's connection id to its `Member`: the time by which it must
be heard from again (its heartbeats, `heard`), the sweeps it holds (its load: pinned, not
yet ended) and, for each, the requests it was sent and has not answered (`Waiting`), which
the broker (offload.pool) answers itself when the worker is lost (`drop`). `Members.pins`
pins a sweep, (peer, sweep_id), to the worker first given it, so its frames and end go
where its state is (`choose`); at most `max_pins` are kept, the least recently used going
first, and pins idle for long are dropped (`unpin_idle`). What the broker tells robots of
its workers is here too: the pool added to a worker's welcome (`with_pool`), and the
`no_worker` answer's message, which says so where workers were refused, by key or at their
CURVE handshake (`no_worker_message`).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

import structlog
from pydantic import ValidationError

from offload.authorised import AuthorisedKeys, label
from offload.codec import MAX_HEADER_BYTES, WireError, pack, unpack_header
from offload.protocol import MAX_POOL_NAMES, NO_WORKER_MESSAGE, PoolInfo, Welcome
from robotd.words import listed

log = structlog.get_logger("offload.pool")
# A worker refused this recently counts as one trying to join: a refused worker connects
# again after its backoff (at most 32 s) plus its missed heartbeats (offload.pool_worker)
REFUSED_RECENT_S = 90.0

# A sweep's requests a worker was sent and has not answered: frames by seq, the end as
# END. At most MAX_WAITING a sweep are kept (the lowest is the one the robot waits on).
END = -1
MAX_WAITING = 64

# Error codes after which the robot goes on with the sweep on the same worker: its load stays
_SWEEP_GOES_ON = frozenset({"busy", "out_of_order"})


def ident_name(ident: bytes) -> str:
    """A worker's ZeroMQ identity as its logs and errors name it: the name our workers give
    themselves (`offload serve --connect` sets its name as its identity), else, for a
    socket that set none (ZeroMQ's five binary bytes), its hex."""
    text = ident.decode("utf-8", errors="replace")
    return text if text.isprintable() and "\ufffd" not in text else "0x" + ident.hex()


@dataclass
class Waiting:
    client: bytes  # the robot connection that sent them (a reconnect sends them again)
    seqs: set[int] = field(default_factory=set)


@dataclass
class Member:
    ident: bytes
    expiry: float
    # (peer, sweep_id) pinned, not yet ended: its load
    sweeps: set[tuple[str, str]] = field(default_factory=set)
    assigned: int = 0  # sweeps ever given; breaks ties so new sweeps rotate
    # (peer, sweep_id) -> its requests not yet answered, answered by the broker if it is lost
    waiting: dict[tuple[str, str], Waiting] = field(default_factory=dict)

    def sent(self, sweep: tuple[str, str], client: bytes, seq: int) -> None:
        w = self.waiting.get(sweep)
        if w is None or w.client != client:
            w = self.waiting[sweep] = Waiting(client)
        if len(w.seqs) < MAX_WAITING:
            w.seqs.add(seq)

    def answered(self, sweep: tuple[str, str], seq: int) -> None:
        w = self.waiting.get(sweep)
        if w is not None:
            w.seqs.discard(seq)
            if not w.seqs:
                del self.waiting[sweep]

    def replied(
        self, sweep: tuple[str, str], kind: str | None, code: str | None, seq: int | None
    ) -> None:
        """The worker answered a request of `sweep` with a reply of `kind` (and an error's
        `code`) for `seq` (None: the end)."""
        if kind == "final" or (kind == "error" and code not in _SWEEP_GOES_ON):
            # no longer load, nothing left waiting; the pin stays for a repeated end
            self.sweeps.discard(sweep)
            self.waiting.pop(sweep, None)
        else:  # a frame's stored or decision; busy or out_of_order: sent again
            self.answered(sweep, END if seq is None else seq)


class Members(dict[bytes, Member]):
    """A worker's connection id -> its Member, and the sweeps pinned to them (module
    docstring)."""

    def __init__(self, max_pins: int) -> None:
        super().__init__()
        self.max_pins = max_pins
        # a robot's key (z85, "" insecure) as the lines name it: the broker gives it the
        # authorised robots' names (AuthorisedKeys.name_of); else its first characters
        self.robot_name: Callable[[str], str] = lambda key: label({}, key)
        # (peer, sweep) -> (worker, last used), least recently used first
        self.pins: OrderedDict[tuple[str, str], tuple[bytes, float]] = OrderedDict()
        self._rr = 0

    def heard(self, ident: bytes, liveness_s: float) -> Member:
        """The worker `ident` was heard from (joining where it is new): live for another
        `liveness_s` seconds."""
        m = self.get(ident)
        if m is None:  # READY, or a worker that outlived a broker restart: either way it is live
            m = self[ident] = Member(ident, 0.0)
            log.info("worker_ready", worker=ident_name(ident), workers=len(self))
        m.expiry = time.monotonic() + liveness_s
        return m

    def choose(self, sweep: tuple[str, str] | None, opens: bool = False) -> Member | None:
        """The worker for a request of `sweep` ((peer, sweep_id); None: any, in turn); None
        if there is none.
        `opens` (a seq-0 frame: a new sweep or a replay) counts the sweep as its load."""
        now = time.monotonic()
        if sweep is not None and sweep in self.pins:
            ident, _ = self.pins[sweep]
            if ident in self:
                self.pins[sweep] = (ident, now)
                self.pins.move_to_end(sweep)
                m = self[ident]
                if opens:
                    m.sweeps.add(sweep)
                return m
        if not self:
            return None
        if sweep is None:  # hello and garbage: any worker, in turn
            self._rr += 1
            return list(self.values())[self._rr % len(self)]
        m = min(self.values(), key=lambda w: (len(w.sweeps), w.assigned))
        m.sweeps.add(sweep)
        m.assigned += 1
        self.pins[sweep] = (m.ident, now)
        self.pins.move_to_end(sweep)
        while len(self.pins) > self.max_pins:
            self.unpin(next(iter(self.pins)))
        log.info(
            "sweep_pinned",
            sweep=sweep[1],
            robot=self.robot_name(sweep[0]),
            worker=ident_name(m.ident),
        )
        return m

    def unpin(self, sweep: tuple[str, str]) -> None:
        ident, _ = self.pins.pop(sweep)
        if ident in self:
            self[ident].sweeps.discard(sweep)
            self[ident].waiting.pop(sweep, None)

    def drop(self, ident: bytes, why: str) -> Member | None:
        """Drop the worker `ident` (lost: `why`) with its pins; the Member dropped, whose
        `waiting` the broker answers, or None where it was not a member."""
        m = self.pop(ident, None)
        if m is None:
            return None
        for s in m.sweeps:
            self.pins.pop(s, None)
        log.warning(
            "worker_lost",
            worker=ident_name(ident),
            why=why,
            sweeps=sorted(s for _, s in m.sweeps),
            robots=sorted({self.robot_name(p) for p, _ in m.sweeps}),
            waiting=len(m.waiting),
            workers=len(self),
        )
        return m

    def expired(self, now: float) -> list[bytes]:
        """The workers not heard from in time (`heard`) at `now` (time.monotonic())."""
        return [i for i, m in self.items() if m.expiry < now]

    def unpin_idle(self, now: float, ttl_s: float) -> None:
        """Drop the pins unused for `ttl_s` seconds at `now` (time.monotonic())."""
        # least recently used first: the expired ones are at the front
        while self.pins and now - next(iter(self.pins.values()))[1] > ttl_s:
            self.unpin(next(iter(self.pins)))


# Why a worker's CURVE handshake failed (offload.handshakes' kinds), said in `no_worker`;
# ZeroMQ names neither the worker's address nor its key there, so neither is said.
_HANDSHAKE_WHY = {
    "wrong_server_key": "one failed its CURVE handshake holding another broker key than "
    "this broker's (its --keys folder is another `offload keys init`'s)",
    "no_curve": "one connected without CURVE (`offload serve --connect --insecure`)",
    "protocol_error": "one's CURVE handshake failed on a protocol error",
}
_HANDSHAKE_FIX = {
    "wrong_server_key": "give each worker this broker's worker.key and worker.key_secret "
    "in its --keys folder",
    "no_curve": "start each worker with --keys (this broker's worker.key and "
    "worker.key_secret), or run this broker --insecure too",
    "protocol_error": "give each worker this broker's worker.key and worker.key_secret in "
    "its --keys folder",
}
_BROKEN_OFF = (
    "something connected to this broker's backend and closed during the CURVE handshake: "
    "a worker started without CURVE (give it --keys, this broker's worker.key and "
    "worker.key_secret), one that gave up waiting on this broker, or a port check; a "
    "worker that runs and does not join logs `broker_silent`"
)


def no_worker_message(
    workers: AuthorisedKeys | None, handshakes: list[str] | tuple[str, ...] = ()
) -> str:
    """The `no_worker` answer's message: where workers were refused lately (their key not
    in `workers/`, revoked, or their CURVE handshake failed before a key was seen:
    `handshakes`, the kinds offload.handshakes tells, the most recent first), that and
    what to change; else to start one. Only what the broker saw is said: a refused
    handshake gives no address, a handshake broken off no cause."""
    keys = [] if workers is None else workers.refused_within(REFUSED_RECENT_S)
    failed = [h for h in handshakes if h in _HANDSHAKE_WHY]
    why, fix = [], []
    if keys:
        assert workers is not None
        why.append(
            f"their key ({listed(keys, 3)}) is not in {workers.folder} (revoked, or never "
            "copied there)"
        )
        fix.append(
            f"copy their public key (worker.key of their --keys folder) into {workers.folder}"
        )
    for h in failed:
        why.append(_HANDSHAKE_WHY[h])
        fix.append(_HANDSHAKE_FIX[h])
    if why:
        # a handshake broken off beside these is most likely one of them (a worker without
        # CURVE closes as soon as it reads this broker's greeting): not said again
        return (
            f"{NO_WORKER_MESSAGE}, but workers tried to join and this broker refused them "
            f"within the last {REFUSED_RECENT_S:g} s: {'; '.join(why)}. The workers run: "
            f"{'; '.join(dict.fromkeys(fix))}"
        )
    if "handshake_broken_off" in handshakes:
        return (
            f"{NO_WORKER_MESSAGE}; within the last {REFUSED_RECENT_S:g} s {_BROKEN_OFF}; "
            "where none runs, start `offload serve --connect` on a worker host"
        )
    return f"{NO_WORKER_MESSAGE}: start `offload serve --connect` on a worker host"


def with_pool(header: bytes, members: Members) -> bytes:
    """A worker's welcome `header` with what the broker knows of the pool (`Welcome.pool`:
    the workers up, the first MAX_POOL_NAMES by name); any other header as it is."""
    try:
        welcome = Welcome.model_validate(unpack_header(header))
    except (WireError, ValidationError):  # not a welcome, or not one we can read: as sent
        return header
    names = sorted(ident_name(i) for i in members)
    pool = PoolInfo(workers_up=len(names), workers=names[:MAX_POOL_NAMES])
    out = pack(welcome.model_copy(update={"pool": pool}))
    if len(out) > MAX_HEADER_BYTES:  # long names beside 400 long places: the count alone
        out = pack(welcome.model_copy(update={"pool": PoolInfo(workers_up=len(names))}))
    return out
