"""The robot-side offload client: bounded pipelining, spool, timeouts, reconnect and replay.

    client = OffloadClient(["tcp://laptop:5555"], "/var/lib/robotd/spool",
                           server_public_key="keys/worker.key",
                           client_keys="keys/robot.key_secret")
    client.start_sweep("s42", "localise")
    client.send_frame("s42", 0, heading_deg=0.0, odometry=(0, 0, 0), jpeg_bytes=jpg,
                      width=640, height=480)          # returns at once (window not full)
    d = client.decision_for("s42", 0, timeout_s=5)     # DecisionMsg: scores, safe, ...
    final = client.end_sweep("s42", timeout_s=60)      # Final; final.decision
    client.close()

Every frame is written to the spool (fsync + rename) before it is sent and stays there
until the sweep's `final` arrives. At most `max_in_flight` requests are unanswered; when
`timeout_s` passes without any reply (an end: its own timeout, once a connection is up),
the socket is closed (linger 0), reopened to the next endpoint and everything unanswered is
sent again (zguide Lazy Pirate); so it is at once when the connection to a worker or broker
that had answered the handshake drops (the process gone, or the network silent for
`offload.connection`'s heartbeat timeout). A worker that
does not know the sweep (it restarted, or another one took over) answers `unknown_sweep`
and the whole sweep is replayed from seq 0 out of the spool. A worker that answers `busy`
(its database locked by another process; it still holds the sweep) gets the same request
again after a backoff, up to `retries` times in a row, then WorkerBusyError: the sweep stays
spooled and open, and the next call tries again. After `retries` tries in a row that
brought no new answer (timeouts, drops, a broker's `no_worker`, a pool worker lost again
before the sweep moved on; a replay's repeated answers are not new), WorkerUnavailableError.
Not thread-safe: use one thread.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import cast

import structlog
import zmq
from pydantic import ValidationError

from offload import keys
from offload.codec import WireError, decode, pack
from offload.connection import Connection
from offload.protocol import (
    DecisionMsg,
    Encoding,
    End,
    Error,
    Final,
    Frame,
    Hello,
    Mode,
    Stored,
    Welcome,
)
from offload.spool import Spool
from robotd.errors import (
    ConfigError,
    OffloadError,
    ProtocolError,
    WorkerBusyError,
    WorkerUnavailableError,
)

log = structlog.get_logger("offload.client")
END = -1  # the outbox item (sweep, END) is the sweep's end message
CANCEL_POLL_S = 0.2  # how soon a wait for the worker sees `cancelled`
MAX_REPLAYS = 10  # per sweep: a worker that keeps forgetting it is a bug, not a glitch
BUSY_BACKOFF_S = 0.5  # the first wait before a request the worker was busy for goes again
# The worker's answer to a request it could not take yet (its database locked by another
# process for longer than it waits); compared as a string, so a worker's older protocol
# module without the code does not matter here.
BUSY = "busy"
# The name a pool broker answers in for itself (offload.pool): its `unknown_sweep` says the
# worker holding the sweep was lost, the pool's counterpart of a dropped connection.
BROKER = "broker"
Ack = DecisionMsg | Stored
Item = tuple[str, int]  # (sweep_id, seq or END)


@dataclass
class _SweepState:
    mode: Mode
    place: str | None
    visit: str | None
    acked: dict[int, Ack] = field(default_factory=dict)
    frame_count: int | None = None  # set by end_sweep
    end_timeout_s: float = 60.0
    final: Final | None = None
    error: OffloadError | None = None
    replays: int = 0
    progressed: bool = False  # a new answer since the sweep's last replay
    busy: int = 0  # `busy` answers in a row
    parked: Item | None = None  # the request given up on busy: the next call sends it again


class OffloadClient:
    """A connection to one offload worker or pool broker, with failover over `endpoints`.

    Secure by default: give `server_public_key` (Z85 bytes or a path to ``worker.key``) and
    `client_keys` (a `keys.KeyPair` or a path to ``robot.key_secret``), or `insecure=True`
    for a worker started with ``--insecure``. Raises ConfigError otherwise.
    """

    def __init__(
        self,
        endpoints: list[str],
        spool_dir: str | os.PathLike[str],
        server_public_key: bytes | str | os.PathLike[str] | None = None,
        client_keys: keys.KeyPair | str | os.PathLike[str] | None = None,
        insecure: bool = False,
        max_in_flight: int = 4,
        timeout_s: float = 5.0,
        retries: int = 3,
        cancelled: Callable[[], bool] | None = None,
        keep_final_spool: bool = False,
    ) -> None:
        """`cancelled`, where given, is asked while a call waits for the worker: once it
        says True the call raises OffloadError instead of waiting out its retries (robotd's
        stop and shutdown, which must not wait `retries` x `timeout_s` for a worker that
        is gone). With `keep_final_spool` a sweep's spool stays after its final answer
        until `abandon` (robotd drops it once the job's result is recorded, so a crash in
        between resumes the sweep instead of losing its result)."""
        if not endpoints:
            raise ConfigError("offload client: no endpoints")
        if max_in_flight < 1:
            raise ConfigError("offload client: max_in_flight must be >= 1")
        self._server_key: bytes | None = None
        self._client_keys: keys.KeyPair | None = None
        if not insecure:
            if server_public_key is None or client_keys is None:
                raise ConfigError(
                    "offload client: give server_public_key and client_keys "
                    "(offload keys init), or insecure=True"
                )
            self._server_key = (
                server_public_key
                if isinstance(server_public_key, bytes)
                else keys.load_public(server_public_key)
            )
            self._client_keys = (
                client_keys
                if isinstance(client_keys, keys.KeyPair)
                else keys.load_keypair(client_keys)
            )
        self.endpoints = list(endpoints)
        self.spool = Spool(spool_dir)
        self.max_in_flight = max_in_flight
        self.timeout_s = timeout_s
        self.retries = retries
        self._ctx = zmq.Context()
        self._conn: Connection | None = None
        self._sock: zmq.Socket | None = None  # the connection's socket
        self._ep = 0
        self._outbox: deque[Item] = deque()
        self._in_flight: dict[Item, float] = {}  # item -> its timeout_s, oldest first
        self._later: list[tuple[float, Item]] = []  # (when, item): sent again after a busy
        self._deadline: float | None = None  # no reply by then: reconnect and resend
        # tries in a row that brought no new answer: timeouts, dropped connections and workers
        # a broker lost; answers that only repeat (a replay's) do not reset it
        self._failures = 0
        self._note = ""  # why the last tries failed, for the error message
        self._new: deque[DecisionMsg] = deque()
        self._sweeps: dict[str, _SweepState] = {}
        self._welcome: Welcome | None = None
        self._max_image_bytes: int | None = None  # the last Welcome's limit
        self._refusal: Error | None = None  # an error answering nothing in flight (a hello)
        self.cancelled = cancelled or (lambda: False)
        self.keep_final_spool = keep_final_spool
        self._connect()

    # --- public API ---------------------------------------------------------------------
    def start_sweep(
        self, sweep_id: str, mode: Mode, place: str | None = None, visit: str | None = None
    ) -> None:
        """Open a sweep (spooled at once). Learn sweeps need `place` and `visit`."""
        if sweep_id in self._sweeps:
            raise OffloadError(f"sweep {sweep_id} is already open")
        if (mode == "learn") != (place is not None and visit is not None):
            raise ConfigError("a learn sweep needs place and visit; a localise sweep takes neither")
        self.spool.open_sweep(sweep_id, mode, place, visit)
        self._sweeps[sweep_id] = _SweepState(mode, place, visit)
        log.info("sweep_start", sweep=sweep_id, mode=mode, place=place, visit=visit)

    def send_frame(
        self,
        sweep_id: str,
        seq: int,
        heading_deg: float,
        odometry: tuple[float, float, float] | None,
        jpeg_bytes: bytes,
        width: int,
        height: int,
        capture_time: float | None = None,
        encoding: str = "jpeg",
    ) -> None:
        """Spool frame `seq` durably, then send it.

        Returns without waiting for the answer unless `max_in_flight` requests are
        unanswered; then it waits for room. Raises WorkerUnavailableError after the retry
        budget (the frame stays spooled: `resume` later), OffloadError if the worker
        rejected an earlier frame of this sweep or, as the last worker to answer a hello
        said, takes no image this large (nothing spooled then), ProtocolError for a
        malformed frame.
        """
        st = self._state(sweep_id)
        if seq in self.spool.seqs(sweep_id):
            raise OffloadError(f"sweep {sweep_id} already has seq {seq}")
        limit = self._max_image_bytes
        if limit is not None and len(jpeg_bytes) > limit:
            raise OffloadError(
                f"frame {seq} of sweep {sweep_id}: image of {len(jpeg_bytes)} bytes > the "
                f"worker's limit {limit} (offload serve --max-image-mb)"
            )
        try:
            frame = Frame(
                sweep_id=sweep_id,
                seq=seq,
                mode=st.mode,
                place=st.place,
                visit=st.visit,
                heading_deg=float(heading_deg),
                odometry=None
                if odometry is None
                else (float(odometry[0]), float(odometry[1]), float(odometry[2])),
                capture_time=time.time() if capture_time is None else capture_time,
                # Frame validates it: a bad encoding is a ValidationError, raised below.
                encoding=cast(Encoding, encoding),
                width=width,
                height=height,
                nbytes=len(jpeg_bytes),
            )
        except ValidationError as err:
            raise ProtocolError(f"frame {seq} of sweep {sweep_id}: {err}") from err
        self.spool.put(frame, jpeg_bytes)
        self._outbox.append((sweep_id, seq))
        self._pump(None, lambda: not self._outbox or st.error is not None)
        self._raise_if_failed(st)

    def decisions(self, timeout_s: float = 0.0) -> list[DecisionMsg]:
        """Localise decisions received since the last call, in arrival order.

        Waits up to `timeout_s` for the first one; returns [] if none came.
        """
        self._pump(time.monotonic() + timeout_s, lambda: bool(self._new))
        out = list(self._new)
        self._new.clear()
        return out

    def decision_for(self, sweep_id: str, seq: int, timeout_s: float) -> Ack | None:
        """The reply to frame `seq` (DecisionMsg, or Stored for a learn frame), waiting up
        to `timeout_s`; None if it has not come yet."""
        st = self._state(sweep_id)
        self._pump(time.monotonic() + timeout_s, lambda: seq in st.acked or st.error is not None)
        self._raise_if_failed(st)
        return st.acked.get(seq)

    def end_sweep(self, sweep_id: str, timeout_s: float = 60.0) -> Final:
        """Send the end and wait for the final answer; then drop the sweep's spool (unless
        `keep_final_spool`: then `abandon` drops it).

        `timeout_s` bounds the end's own reply (a learn end extracts the whole visit); the
        call takes at most about ``timeout_s * (retries + 1)``. Raises
        WorkerUnavailableError; WorkerBusyError (one of them) when the worker was busy
        `retries` times in a row, the sweep kept for another call; OffloadError if the
        worker refused the sweep.
        """
        st = self._state(sweep_id)
        seqs = self.spool.seqs(sweep_id)
        if not seqs or seqs != list(range(len(seqs))):
            raise OffloadError(f"sweep {sweep_id}: spooled seqs {seqs} are not 0..n-1")
        if st.frame_count is None:
            st.frame_count, st.end_timeout_s = len(seqs), timeout_s
            self._outbox.append((sweep_id, END))
        # The retry budget normally raises first; this deadline is only a backstop, and
        # bounds the whole call by about timeout_s * (retries + 1) (robotd's watchdog grace).
        self._pump(
            time.monotonic() + timeout_s * (self.retries + 1) + 1.0,
            lambda: st.final is not None or st.error is not None,
        )
        self._raise_if_failed(st)
        if st.final is None:
            raise self._unavailable(f"no final answer to sweep {sweep_id}")
        del self._sweeps[sweep_id]
        return st.final

    def resume(self, sweep_id: str) -> list[int]:
        """Reopen a spooled sweep (after robotd restarted) and replay it; returns its seqs.

        Continue with `send_frame(seq=max(seqs) + 1)` and `end_sweep`. Replies to the
        replayed frames arrive again through `decisions()` / `decision_for()`. Raises
        OffloadError if the sweep is not spooled (never started, or its final was received),
        ProtocolError naming a damaged file: the spool is read back whole first, so a torn
        frame fails the sweep here, not midway through its replay.
        """
        meta, seqs = self.spool.check(sweep_id)
        self._sweeps[sweep_id] = _SweepState(meta["mode"], meta["place"], meta["visit"])  # type: ignore[arg-type]
        self._outbox.extend((sweep_id, s) for s in seqs)
        log.info("sweep_resume", sweep=sweep_id, frames=len(seqs))
        return seqs

    def abandon(self, sweep_id: str) -> None:
        """Forget a sweep and delete its spooled frames (e.g. the job was cancelled)."""
        self._sweeps.pop(sweep_id, None)
        self._forget(sweep_id)
        self.spool.drop(sweep_id)

    def ping(self, timeout_s: float = 2.0) -> Welcome:
        """Ask any worker who it is; WorkerUnavailableError if none answers in `timeout_s`,
        OffloadError with the worker's message if it refused the hello (bad_version)."""
        self._welcome = self._refusal = None
        assert self._sock is not None
        self._sock.send(pack(Hello(client=f"robot-{os.getpid()}")))
        self._pump(
            time.monotonic() + timeout_s,
            lambda: self._welcome is not None or self._refusal is not None,
        )
        if self._welcome is None and self._refusal is not None:
            r = self._refusal
            raise OffloadError(f"worker {r.worker} refused hello: {r.code}: {r.message}")
        if self._welcome is None:
            raise self._unavailable(f"no hello answered within {timeout_s:g} s")
        return self._welcome

    @property
    def endpoint(self) -> str:
        """The endpoint currently connected to."""
        return self.endpoints[self._ep]

    def close(self) -> None:
        """Close the socket (linger 0); spooled sweeps stay on disk. Safe to call twice."""
        if self._conn is not None:
            self._conn.close()
            self._conn = self._sock = None
            self._ctx.term()

    def __enter__(self) -> OffloadClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- machinery ---------------------------------------------------------------------
    def _state(self, sweep_id: str) -> _SweepState:
        try:
            return self._sweeps[sweep_id]
        except KeyError:
            raise OffloadError(f"sweep {sweep_id} is not open (start_sweep or resume)") from None

    def _raise_if_failed(self, st: _SweepState) -> None:
        err = st.error
        if err is None:
            return
        if isinstance(err, WorkerBusyError) and st.parked is not None:
            # Not the sweep's end: the worker holds it and the spool too, so the next call
            # (or robotd's retry of the job) sends the request again with a fresh budget.
            sweep_id, seq = st.parked
            st.error, st.busy, st.parked = None, 0, None
            self._requeue(sweep_id, st, seq)
        raise err

    def _unavailable(self, detail: str) -> WorkerUnavailableError:
        return WorkerUnavailableError(
            f"no offload worker answered at {', '.join(self.endpoints)} ({detail}){self._note}",
            "is `offload serve` running there, and does it hold this robot's key?",
        )

    def _connect(self) -> None:
        self._conn = Connection(self._ctx, self.endpoint, self._client_keys, self._server_key)
        self._sock = self._conn.sock

    def _failed_try(self) -> None:
        """Count a try that brought no new answer; WorkerUnavailableError past `retries`."""
        self._failures += 1
        if self._failures > self.retries:
            # a try ends by its reply timeout, a dropped connection or a pool without worker
            raise self._unavailable(
                f"{self._failures} tries in a row without a new answer, {self.timeout_s:g} s "
                "a reply timeout"
            )

    def _reconnect(self) -> None:
        self._failed_try()
        assert self._conn is not None
        self._conn.close()
        old = self.endpoint
        self._ep = (self._ep + 1) % len(self.endpoints)
        self._connect()
        # Everything unanswered goes again, oldest first; workers answer repeats idempotently.
        resend = sorted(self._in_flight, key=lambda it: (it[0], it[1] if it[1] >= 0 else 1 << 30))
        self._outbox.extendleft(reversed(resend))
        self._in_flight.clear()
        self._deadline = None
        log.warning(
            "reconnect", was=old, now=self.endpoint, attempt=self._failures, resend=len(resend)
        )

    def _pump(self, deadline: float | None, done: Callable[[], bool]) -> None:
        """Send what the window allows and handle replies until `done()` or `deadline`.

        `deadline=None` waits as long as the retry budget allows (then raises).
        """
        while True:
            if self.cancelled():
                raise OffloadError("the wait for the offload worker was cancelled")
            self._fill()
            idle = not self._in_flight and not self._outbox and not self._later
            if done() or (deadline is None and idle):
                return
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                return
            if self._deadline is not None and now >= self._deadline:
                self._reconnect()
                continue
            ends = [t for t in (deadline, self._deadline) if t is not None]
            ends += [when for when, _ in self._later[:1]]
            wait_s = min(ends) - now if ends else self.timeout_s
            assert self._conn is not None and self._sock is not None
            # in slices, so that a cancel is seen within CANCEL_POLL_S
            was_up = self._conn.up
            replies, dropped = self._conn.wait(max(1, int(min(wait_s, CANCEL_POLL_S) * 1000)))
            if self._conn.up and not was_up:
                self._arm()  # connected: what is in flight gets its own timeout from now
            if replies:
                while self._sock.poll(0):
                    self._on_reply(self._sock.recv_multipart())
            if dropped and self._in_flight:
                # what was on the dropped connection is lost: send it again now (a new
                # socket, as on a timeout), not when the timeout would have said so. Here,
                # not by the deadline: the next frame sent would push that back again.
                log.warning(
                    "connection_dropped", endpoint=self.endpoint, unanswered=len(self._in_flight)
                )
                self._note = f" (the connection to {self.endpoint} dropped before an answer)"
                self._reconnect()

    def _fill(self) -> None:
        assert self._sock is not None
        now = time.monotonic()
        due = [it for when, it in self._later if when <= now]
        if due:  # their backoff is over: they go first, as they went before
            self._later = [(when, it) for when, it in self._later if when > now]
            self._outbox.extendleft(reversed(due))
        while self._outbox and len(self._in_flight) < self.max_in_flight:
            sweep_id, seq = item = self._outbox.popleft()
            st = self._sweeps.get(sweep_id)
            if st is None or st.error is not None:
                continue
            if seq == END:
                assert st.frame_count is not None
                self._sock.send(pack(End(sweep_id=sweep_id, frame_count=st.frame_count)))
                timeout = st.end_timeout_s
            else:
                frame, image = self.spool.get(sweep_id, seq)
                self._sock.send_multipart([pack(frame), image], copy=False)
                timeout = self.timeout_s
            self._in_flight[item] = timeout
            self._arm()

    def _arm(self) -> None:
        # The reply clock restarts on every reply, so a slow but working worker is fine.
        # An end's long timeout is for a worker working on it: with no connection up (the
        # worker gone, not back yet) none is, and the frame timeout applies until one is.
        if not self._in_flight:
            self._deadline = None
            return
        up = self._conn is not None and self._conn.up
        wait_s = max(self._in_flight.values()) if up else self.timeout_s
        self._deadline = time.monotonic() + wait_s

    def _on_reply(self, parts: list[bytes]) -> None:
        try:
            msg, _ = decode(parts)
        except WireError as err:
            log.warning("bad_reply", error=str(err))
            return
        if isinstance(msg, Error) and msg.code == "no_worker":
            # The broker is up but has no worker: not progress, so the budget still runs,
            # but the next try comes after a backoff rather than the whole timeout (a learn's
            # end: a minute), so a worker that rejoins (restarted by systemd) is used at once.
            self._note = f" (broker {self.endpoint}: no worker available)"
            if self._deadline is not None:
                retry_s = min(BUSY_BACKOFF_S * 2**self._failures, self.timeout_s)
                self._deadline = min(self._deadline, time.monotonic() + retry_s)
            return
        if isinstance(msg, Error) and msg.sweep_id is None:
            # Refused before the worker could read whose it was (too_large, bad_version ...):
            # not progress either; the worker answers in order, so it is the oldest request.
            self._on_refusal(msg)
            return
        if isinstance(msg, Welcome):
            self._progress()
            self._welcome, self._max_image_bytes = msg, msg.max_image_bytes
            return
        sweep_id = getattr(msg, "sweep_id", None)
        st = self._sweeps.get(sweep_id) if sweep_id is not None else None
        if st is None:
            return  # a late answer for a sweep already finished or abandoned
        if _is_progress(msg, st):
            self._progress()
            st.progressed = True
        if not (isinstance(msg, Error) and msg.code == BUSY):
            st.busy = 0
        if isinstance(msg, DecisionMsg | Stored):
            was_waited = self._in_flight.pop((msg.sweep_id, msg.seq), None) is not None
            if msg.seq not in st.acked:
                st.acked[msg.seq] = msg
                if isinstance(msg, DecisionMsg):  # learn acks are progress, not decisions
                    self._new.append(msg)
            if was_waited:
                self._arm()
        elif isinstance(msg, Final):
            self._in_flight.pop((msg.sweep_id, END), None)
            self._arm()
            if st.final is None:
                st.final = msg
                if not self.keep_final_spool:
                    self.spool.drop(msg.sweep_id)
                log.info(
                    "sweep_final",
                    sweep=msg.sweep_id,
                    worker=msg.worker,
                    best=msg.decision.best_place if msg.decision else None,
                )
        elif isinstance(msg, Error):
            self._on_error(msg, st)

    def _progress(self) -> None:
        self._failures, self._note = 0, ""

    def _on_refusal(self, err: Error) -> None:
        """An error naming no sweep: the answer to the oldest request in flight."""
        if not self._in_flight:
            self._refusal = err  # ping's hello, or a reply to nothing: said or logged there
            log.warning("refused", code=err.code, error=err.message, worker=err.worker)
            return
        sweep_id, seq = next(iter(self._in_flight))
        st = self._sweeps.get(sweep_id)
        if st is None:  # cannot be: a sweep's requests go with it
            del self._in_flight[(sweep_id, seq)]
            self._arm()
            return
        self._on_error(
            err.model_copy(update={"sweep_id": sweep_id, "seq": None if seq == END else seq}), st
        )

    def _on_error(self, err: Error, st: _SweepState) -> None:
        assert err.sweep_id is not None
        item = (err.sweep_id, END if err.seq is None else err.seq)
        if item not in self._in_flight:
            return  # stale: answers to requests already re-sent after a replay
        if err.code == BUSY:
            self._on_busy(err, st, item)
            return
        if err.code in ("unknown_sweep", "out_of_order"):
            # A pool lost the worker again before the sweep got one new answer: a try (the
            # first loss is not, as a worker killed once moves the sweep even at retries=0).
            stalled = st.replays > 0 and not st.progressed
            st.replays, st.progressed = st.replays + 1, False
            if st.replays > MAX_REPLAYS:
                st.error = OffloadError(f"sweep {err.sweep_id}: replayed {MAX_REPLAYS} times")
                self._forget(err.sweep_id)
                return
            start = err.expected_seq if err.code == "out_of_order" and err.expected_seq else 0
            self._forget(err.sweep_id)
            todo = self._requeue(err.sweep_id, st, start)
            log.warning(
                "replay",
                sweep=err.sweep_id,
                code=err.code,
                from_seq=start,
                frames=todo,
                worker=err.worker,
            )
            if stalled and err.code == "unknown_sweep" and err.worker == BROKER:
                self._note = f" (broker {self.endpoint}: {err.message})"
                self._failed_try()
            return
        what = "end" if err.seq is None else f"frame {err.seq}"
        st.error = OffloadError(
            f"worker {err.worker} rejected {what} of sweep {err.sweep_id}: "
            f"{err.code}: {err.message}"
        )
        self._forget(err.sweep_id)

    def _on_busy(self, err: Error, st: _SweepState, item: Item) -> None:
        """The worker could not take `item` yet (its database locked) and holds the sweep:
        the same request again after a backoff, `retries` times in a row at most."""
        del self._in_flight[item]
        self._arm()
        st.busy += 1
        what = "end" if item[1] == END else f"frame {item[1]}"
        if st.busy > self.retries:
            st.error = WorkerBusyError(
                f"worker {err.worker} was busy for the {what} of sweep {err.sweep_id} "
                f"{st.busy} times in a row: {err.message}",
                "the sweep is kept (spooled here, held there): try it again later",
            )
            st.parked = item
            self._forget(item[0])
            return
        wait_s = min(BUSY_BACKOFF_S * 2 ** (st.busy - 1), self.timeout_s)
        self._later.append((time.monotonic() + wait_s, item))
        self._later.sort()
        log.warning("worker_busy", sweep=item[0], what=what, retry_in_s=wait_s, attempt=st.busy)

    def _requeue(self, sweep_id: str, st: _SweepState, start: int) -> int:
        """Queue the sweep's spooled frames from seq `start` (END: none), then its end if
        it was asked for, ahead of everything else; returns how many."""
        todo = [(sweep_id, s) for s in self.spool.seqs(sweep_id) if start != END and s >= start]
        if st.frame_count is not None:
            todo.append((sweep_id, END))
        self._outbox.extendleft(reversed(todo))
        self._arm()
        return len(todo)

    def _forget(self, sweep_id: str) -> None:
        """Drop a sweep's queued, waiting and in-flight requests (their late replies are
        ignored)."""
        self._outbox = deque(it for it in self._outbox if it[0] != sweep_id)
        self._later = [(when, it) for when, it in self._later if it[0] != sweep_id]
        for it in [it for it in self._in_flight if it[0] == sweep_id]:
            del self._in_flight[it]
        self._arm()


def _is_progress(msg: object, st: _SweepState) -> bool:
    """Whether a reply of sweep `st` is news. A replay's repeated answers and the
    `unknown_sweep` or `out_of_order` that start one are not: a worker that dies on the
    same frame every time (restarted each time) would otherwise reset the tries for ever."""
    if isinstance(msg, DecisionMsg | Stored):
        return msg.seq not in st.acked
    if isinstance(msg, Final):
        return st.final is None
    return not (isinstance(msg, Error) and msg.code in ("unknown_sweep", "out_of_order"))
