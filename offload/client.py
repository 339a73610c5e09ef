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
that had answered the handshake drops (the process gone, or the network silent: ZeroMQ
heartbeats, a ping every `heartbeat_ivl_s`, drop a link that sends nothing back within
`heartbeat_timeout_s` of one, offload.connection). Each such reconnect is a try; after
`retries` tries in a row that brought no new answer, WorkerUnavailableError
(offload.sweep_state counts them). The keys, the connection and the move to the next
endpoint are offload.link's; what each reply does (a decision, a final, a replay on
`unknown_sweep`, a backoff on `busy` ...) is offload.replies'. Not thread-safe: use one
thread.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import structlog
import zmq

from offload import keys
from offload.client_defaults import (
    END_TIMEOUT_S,
    HEARTBEAT_IVL_S,
    HEARTBEAT_TIMEOUT_S,
    MAX_IN_FLIGHT,
    REPLY_TIMEOUT_S,
    RETRIES,
)
from offload.codec import pack
from offload.link import Link
from offload.protocol import (
    DecisionMsg,
    End,
    Error,
    Final,
    Hello,
    Mode,
    Welcome,
)
from offload.replies import ProtocolMismatchError, Replies
from offload.spool import Spool
from offload.sweep_state import END, Ack, SweepBook, SweepState
from robotd.errors import ConfigError, OffloadError

log = structlog.get_logger("offload.client")
CANCEL_POLL_S = 0.2  # how soon a wait for the worker sees `cancelled`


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
        max_in_flight: int = MAX_IN_FLIGHT,
        timeout_s: float = REPLY_TIMEOUT_S,
        retries: int = RETRIES,
        cancelled: Callable[[], bool] | None = None,
        keep_final_spool: bool = False,
        heartbeat_ivl_s: float = HEARTBEAT_IVL_S,
        heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S,
        diagnose: bool = False,
    ) -> None:
        """`cancelled`, where given, is asked while a call waits for the worker: once it
        says True the call raises OffloadError instead of waiting out its retries (robotd's
        stop and shutdown, which must not wait `retries` x `timeout_s` for a worker that
        is gone). With `keep_final_spool` a sweep's spool stays after its final answer
        until `abandon` (robotd drops it once the job's result is recorded, so a crash in
        between resumes the sweep instead of losing its result). The connection pings
        every `heartbeat_ivl_s` and is dropped (a try, as a process gone) when a ping gets
        no traffic back within `heartbeat_timeout_s`, which must exceed the interval:
        a network gone silent is seen within their sum. With `diagnose` (offload.linkcheck)
        the connection records its handshake events (`link_events`) and a failed handshake
        ends a `ping` at once."""
        if not endpoints:
            raise ConfigError("offload client: no endpoints")
        if max_in_flight < 1:
            raise ConfigError("offload client: max_in_flight must be >= 1")
        self.endpoints = list(endpoints)
        self._link = Link(
            self.endpoints,
            server_public_key,
            client_keys,
            insecure,
            heartbeat_ivl_s,
            heartbeat_timeout_s,
            diagnose,
        )
        self.spool = Spool(spool_dir)
        self.max_in_flight = max_in_flight
        self.heartbeat_ivl_s, self.heartbeat_timeout_s = heartbeat_ivl_s, heartbeat_timeout_s
        self._book = SweepBook(
            self.spool, self.endpoints, timeout_s, retries, lambda: self._link.up
        )
        self._replies = Replies(self._book, keep_final_spool, lambda: self.endpoint)
        self.cancelled = cancelled or (lambda: False)
        self._link.open()

    # --- public API ---------------------------------------------------------------------
    def start_sweep(
        self, sweep_id: str, mode: Mode, place: str | None = None, visit: str | None = None
    ) -> None:
        """Open a sweep (spooled at once). Learn sweeps need `place` and `visit`."""
        self._check_open(f"start sweep {sweep_id}")
        if sweep_id in self._book.open:
            raise OffloadError(f"sweep {sweep_id} is already open")
        if (mode == "learn") != (place is not None and visit is not None):
            raise ConfigError("a learn sweep needs place and visit; a localise sweep takes neither")
        self.spool.open_sweep(sweep_id, mode, place, visit)
        self._book.open[sweep_id] = SweepState(mode, place, visit)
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
        self._check_open(f"send frame {seq} of sweep {sweep_id}")
        st = self._book.state(sweep_id)
        if seq in self.spool.seqs(sweep_id):
            raise OffloadError(f"sweep {sweep_id} already has seq {seq}")
        limit = self._replies.max_image_bytes
        if limit is not None and len(jpeg_bytes) > limit:
            raise OffloadError(
                f"frame {seq} of sweep {sweep_id}: image of {len(jpeg_bytes)} bytes > the "
                f"worker's limit {limit} (offload serve --max-image-mb)"
            )
        frame = st.frame(
            sweep_id,
            seq,
            heading_deg,
            odometry,
            capture_time,
            encoding,
            nbytes=len(jpeg_bytes),
            width=width,
            height=height,
        )
        self.spool.put(frame, jpeg_bytes)
        self._book.outbox.append((sweep_id, seq))
        self._pump(None, lambda: not self._book.outbox or st.error is not None)
        self._book.raise_if_failed(st)

    def decisions(self, timeout_s: float = 0.0) -> list[DecisionMsg]:
        """Localise decisions received since the last call, in arrival order.

        Waits up to `timeout_s` for the first one; returns [] if none came.
        """
        self._check_open("wait for decisions")
        new = self._replies.new
        self._pump(time.monotonic() + timeout_s, lambda: bool(new))
        out = list(new)
        new.clear()
        return out

    def decision_for(self, sweep_id: str, seq: int, timeout_s: float) -> Ack | None:
        """The reply to frame `seq` (DecisionMsg, or Stored for a learn frame), waiting up
        to `timeout_s`; None if it has not come yet."""
        self._check_open(f"wait for frame {seq} of sweep {sweep_id}")
        st = self._book.state(sweep_id)
        self._pump(time.monotonic() + timeout_s, lambda: seq in st.acked or st.error is not None)
        self._book.raise_if_failed(st)
        return st.acked.get(seq)

    def end_sweep(self, sweep_id: str, timeout_s: float = END_TIMEOUT_S) -> Final:
        """Send the end and wait for the final answer; then drop the sweep's spool (unless
        `keep_final_spool`: then `abandon` drops it).

        `timeout_s` bounds the end's own reply (a learn end extracts the whole visit); the
        call takes at most about ``timeout_s * (retries + 1)``. Raises
        WorkerUnavailableError; WorkerBusyError (one of them) when the worker was busy
        `retries` times in a row, the sweep kept for another call; OffloadError if the
        worker refused the sweep.
        """
        self._check_open(f"end sweep {sweep_id}")
        st = self._book.state(sweep_id)
        seqs = self.spool.seqs(sweep_id)
        if not seqs or seqs != list(range(len(seqs))):
            raise OffloadError(f"sweep {sweep_id}: spooled seqs {seqs} are not 0..n-1")
        if st.frame_count is None:
            st.frame_count, st.end_timeout_s = len(seqs), timeout_s
            self._book.outbox.append((sweep_id, END))
        # The retry budget normally raises first; this deadline is only a backstop, and
        # bounds the whole call by about timeout_s * (retries + 1) (robotd's watchdog grace).
        self._pump(
            time.monotonic() + timeout_s * (self.retries + 1) + 1.0,
            lambda: st.final is not None or st.error is not None,
        )
        self._book.raise_if_failed(st)
        if st.final is None:
            raise self._book.unavailable(f"no final answer to sweep {sweep_id}")
        del self._book.open[sweep_id]
        return st.final

    def resume(self, sweep_id: str) -> list[int]:
        """Reopen a spooled sweep (after robotd restarted) and replay it; returns its seqs.

        Continue with `send_frame(seq=max(seqs) + 1)` and `end_sweep`. Replies to the
        replayed frames arrive again through `decisions()` / `decision_for()`. Raises
        OffloadError if the sweep is not spooled (never started, or its final was received),
        ProtocolError naming a damaged file: the spool is read back whole first, so a torn
        frame fails the sweep here, not midway through its replay.
        """
        self._check_open(f"resume sweep {sweep_id}")
        meta, seqs = self.spool.check(sweep_id)
        state = SweepState(meta["mode"], meta["place"], meta["visit"])  # type: ignore[arg-type]
        self._book.open[sweep_id] = state
        self._book.outbox.extend((sweep_id, s) for s in seqs)
        log.info("sweep_resume", sweep=sweep_id, frames=len(seqs))
        return seqs

    def take_link_counts(self, sweep_id: str) -> dict[str, int]:
        """What the link cost the sweep since the last call: `reconnects` (a dropped or
        silent connection, reopened) and `frames_replayed` (sent again from the spool to a
        worker that did not know the sweep: one restarted), where not 0."""
        return self._replies.link_counts.pop(sweep_id, {})

    def abandon(self, sweep_id: str) -> None:
        """Forget a sweep and delete its spooled frames (e.g. the job was cancelled)."""
        self._book.open.pop(sweep_id, None)
        self._replies.link_counts.pop(sweep_id, None)
        self._book.forget(sweep_id)
        self.spool.drop(sweep_id)

    def ping(self, timeout_s: float = 2.0) -> Welcome:
        """Ask any worker who it is; WorkerUnavailableError if none answers in `timeout_s`,
        ProtocolMismatchError (an OffloadError) naming both versions if it speaks another
        protocol version (it answered `bad_version`, or in its version), OffloadError with
        the worker's message if it refused the hello otherwise. With `diagnose`, a failed
        handshake raises WorkerUnavailableError at once."""
        self._check_open("ping")
        got = self._replies
        got.welcome = got.refusal = got.mismatch = None
        conn = self._link.conn  # a ping sends no sweep's request, so nothing reconnects it
        self._link.send([pack(Hello(client=f"robot-{os.getpid()}"))])
        self._pump(
            time.monotonic() + timeout_s,
            lambda: (
                got.welcome is not None
                or got.refusal is not None
                or got.mismatch is not None
                or conn.handshake_failed
            ),
        )
        if got.welcome is None and got.mismatch is not None:
            raise got.mismatch
        if got.welcome is None and got.refusal is not None:
            r = got.refusal
            if r.code == "no_worker":  # a pool broker, up, with no worker joined
                raise self._book.unavailable("the pool broker answered `no_worker`")
            raise OffloadError(f"worker {r.worker} refused hello: {r.code}: {r.message}")
        if got.welcome is None and conn.handshake_failed:
            raise self._book.unavailable("the handshake failed")
        if got.welcome is None:
            raise self._book.unavailable(f"no hello answered within {timeout_s:g} s")
        return got.welcome

    @property
    def refusal(self) -> Error | None:
        """The error the last `ping`'s hello was answered with (bad_version, a pool's
        no_worker), or None."""
        return self._replies.refusal

    @property
    def mismatch(self) -> ProtocolMismatchError | None:
        """Where the worker was last heard speaking another protocol version, the error
        saying so (both versions), else None."""
        return self._replies.mismatch

    @property
    def link_events(self) -> list[tuple[zmq.Event, int]]:
        """The current connection's monitor events and their values, in order; recorded
        only with `diagnose` (offload.linkcheck)."""
        return self._link.events

    @property
    def timeout_s(self) -> float:
        """A frame's reply timeout (s): no reply that long, reconnect and resend."""
        return self._book.timeout_s

    @property
    def retries(self) -> int:
        """Tries in a row without a new answer allowed before WorkerUnavailableError."""
        return self._book.retries

    @property
    def keep_final_spool(self) -> bool:
        """Whether a sweep's spool stays after its final answer, until `abandon`."""
        return self._replies.keep_final_spool

    def waiting(self) -> dict[str, Any] | None:
        """What waits for the worker now (SweepBook.waiting), at which endpoint, and for how
        long the connection's CURVE handshake has been under way (`handshake_s`; None once
        it is up): a slow link's, which status tells from a worker gone quiet."""
        got = self._book.waiting()
        if not got:
            return None
        hs = self._link.handshaking_s
        return {
            **got,
            "endpoint": self.endpoint,
            "handshake_s": None if hs is None else round(hs, 1),
        }

    @property
    def endpoint(self) -> str:
        """The endpoint currently connected to."""
        return self._link.endpoint

    def close(self) -> None:
        """Close the socket (linger 0); spooled sweeps stay on disk (a new client resumes
        them). Safe to call twice. Every call but `abandon` then raises OffloadError."""
        self._link.close()

    def __enter__(self) -> OffloadClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- machinery ---------------------------------------------------------------------
    def _check_open(self, what: str) -> None:
        # checked before anything is spooled or queued: with the socket gone, the first
        # send would fail on it (an AssertionError), a frame already spooled
        if self._link.closed:
            raise OffloadError(
                f"offload client closed: cannot {what}; make a new OffloadClient (the sweeps"
                " spooled stay, and resume there)"
            )

    def _reconnect(self) -> None:
        self._book.failed_try()
        old = self._link.fail_over()
        resend = self._book.resend_unanswered()
        for sweep_id in self._book.open:
            self._replies.count(sweep_id, "reconnects")
        log.warning(
            "reconnect", was=old, now=self.endpoint, attempt=self._book.failures, resend=resend
        )

    def _timed_out(self) -> None:
        """No reply within the reply timeout: a try, said as what the connection did.

        A TCP connection accepted whose handshake is still under way is not silence from
        a worker but a slow link (about four round trips: 14 s at a 4 s round trip), a
        path that passes nothing on, or a worker stopped: a new connection would start the
        handshake over, so where it would be to the same endpoint the try is counted and
        the connection kept, the requests queued on it (ZeroMQ ends a handshake itself
        after its handshake_ivl, 30 s, and connects again)."""
        book, link, ep = self._book, self._link, self.endpoint
        under_way_s = link.handshaking_s
        took_s = link.handshake_took_s
        if under_way_s is not None:
            book.tried(
                "handshake",
                f" (the TCP connection to {ep} was accepted, but its ZeroMQ handshake was "
                f"still under way {under_way_s:.1f} s later)",
            )
            if link.one_endpoint:
                book.failed_try()
                book.arm()
                log.warning(
                    "handshake_under_way",
                    endpoint=ep,
                    under_way_s=round(under_way_s, 1),
                    attempt=book.failures,
                )
                return
        elif link.up and took_s is not None and took_s > book.timeout_s:
            book.tried(
                "slow",
                f" (the link to {ep} is slow: its handshake took {took_s:.1f} s, and no reply "
                f"came within {book.timeout_s:g} s)",
            )
        self._reconnect()

    def _pump(self, deadline: float | None, done: Callable[[], bool]) -> None:
        """Send what the window allows and handle replies until `done()` or `deadline`.

        `deadline=None` waits as long as the retry budget allows (then raises).
        """
        book = self._book
        while True:
            if self.cancelled():
                raise OffloadError("the wait for the offload worker was cancelled")
            self._fill()
            if done() or (deadline is None and book.idle):
                return
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                # What has come meanwhile is taken all the same, without waiting: robotd
                # reads the decisions between frames with a timeout of 0, and answers left
                # in the socket until the window filled lagged its live view by frames
                # and showed a worker that had answered as one not answering (`waiting`).
                self._receive(0)
                return
            if book.deadline is not None and now >= book.deadline:
                self._timed_out()
                continue
            ends = [t for t in (deadline, book.deadline) if t is not None]
            ends += [when for when, _ in book.later[:1]]
            wait_s = min(ends) - now if ends else self.timeout_s
            # in slices, so that a cancel is seen within CANCEL_POLL_S
            self._receive(max(1, int(min(wait_s, CANCEL_POLL_S) * 1000)))

    def _receive(self, timeout_ms: int) -> None:
        """Wait up to `timeout_ms` for replies and connection events; take the replies."""
        book, conn = self._book, self._link.conn
        was_up = conn.up
        replies, dropped = conn.wait(timeout_ms)
        if conn.up and not was_up:
            book.arm()  # connected: what is in flight gets its own timeout from now
        if replies:
            while conn.sock.poll(0):
                self._replies.take(conn.sock.recv_multipart())
        if dropped and book.in_flight:
            # what was on the dropped connection is lost: send it again now (a new
            # socket, as on a timeout), not when the timeout would have said so. Here,
            # not by the deadline: the next frame sent would push that back again.
            log.warning(
                "connection_dropped", endpoint=self.endpoint, unanswered=len(book.in_flight)
            )
            book.tried("dropped", f" (the connection to {self.endpoint} dropped before an answer)")
            self._reconnect()

    def _fill(self) -> None:
        book = self._book
        book.release_due()
        while book.outbox and len(book.in_flight) < self.max_in_flight:
            sweep_id, seq = item = book.outbox.popleft()
            st = book.open.get(sweep_id)
            if st is None or st.error is not None:
                continue
            if seq == END:
                assert st.frame_count is not None
                parts = [pack(End(sweep_id=sweep_id, frame_count=st.frame_count))]
                timeout = st.end_timeout_s
            else:
                frame, image = self.spool.get(sweep_id, seq)
                parts = [pack(frame), image]
                timeout = self.timeout_s
            self._link.send(parts)
            book.sent(item, timeout)
