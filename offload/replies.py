"""How the robot-side client takes the replies of a worker or pool broker.

A decision or stored answers its frame and a final its sweep (the spool is dropped then,
unless kept for robotd). A worker that does not know the sweep (it restarted, or another
one took over) answers `unknown_sweep` and the whole sweep is replayed from seq 0 out of
the spool (`out_of_order`: from the seq the worker expects). A worker that answers `busy`
(its database locked by another process; it still holds the sweep) gets the same request
again after a backoff, up to `retries` times in a row, then WorkerBusyError: the sweep
stays spooled and open, and the next call tries again. A pool broker's `no_worker` is a
try without a new answer that is tried again after a backoff rather than the whole reply
timeout. An error naming no sweep (too_large, bad_version ...) is the answer to the
oldest request in flight, or, with nothing in flight, to a hello. A `bad_version` (read
whatever its header's version: an older worker answers in its own) or a reply in another
protocol version is a ProtocolMismatchError for every open sweep at once, never retried:
no try of this robot's would ever be answered. Which answers count as new, and the tries,
are offload.sweep_state's.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

import structlog

from offload.codec import VersionMismatchError, WireError, decode, peer_version
from offload.protocol import PROTOCOL_VERSION, DecisionMsg, Error, Final, Stored, Welcome
from offload.sweep_state import END, MAX_REPLAYS, Item, SweepBook, SweepState, is_progress
from robotd.errors import OffloadError, WorkerBusyError

log = structlog.get_logger("offload.client")
BUSY_BACKOFF_S = 0.5  # the first wait before a request the worker was busy for goes again
# The worker's answer to a request it could not take yet (its database locked by another
# process for longer than it waits); compared as a string, so a worker's older protocol
# module without the code does not matter here.
BUSY = "busy"
# The name a pool broker answers in for itself (offload.pool): its `unknown_sweep` says the
# worker holding the sweep was lost, the pool's counterpart of a dropped connection.
BROKER = "broker"
UPGRADE = "upgrade robotd and the workers together (docs/offload.md, Upgrading)"


class ProtocolMismatchError(OffloadError):
    """The worker at `endpoint` speaks protocol `peer_version` (None: it did not say which),
    not this robotd's: permanent, as no try would be answered. `said` is its message."""

    def __init__(self, endpoint: str, peer_version: int | None, worker: str, said: str) -> None:
        speaks = (
            f"speaks protocol {peer_version}, this robotd {PROTOCOL_VERSION}"
            if peer_version is not None
            else f"speaks another protocol than this robotd's {PROTOCOL_VERSION} (it said: {said})"
        )
        super().__init__(f"the worker at {endpoint} {speaks}: {UPGRADE}")
        self.endpoint, self.peer_version, self.worker, self.said = (
            endpoint,
            peer_version,
            worker,
            said,
        )


class Replies:
    """Applies each reply to the sweeps in `book` and keeps what it brought for the
    client's calls: the localise decisions not yet given out, the last Welcome (and its
    image limit), and a refusal that answered nothing in flight. `endpoint()` is the
    endpoint connected to, for the error messages."""

    def __init__(
        self, book: SweepBook, keep_final_spool: bool, endpoint: Callable[[], str]
    ) -> None:
        self.book = book
        self.keep_final_spool = keep_final_spool
        self._endpoint = endpoint
        self.new: deque[DecisionMsg] = deque()
        self.welcome: Welcome | None = None
        self.max_image_bytes: int | None = None  # the last Welcome's limit
        self.refusal: Error | None = None  # an error answering nothing in flight (a hello)
        self.mismatch: ProtocolMismatchError | None = None  # the peer speaks another version
        # per sweep: `reconnects` (the client's) and `frames_replayed`, for robotd's record
        self.link_counts: dict[str, dict[str, int]] = {}

    def count(self, sweep_id: str, key: str, n: int = 1) -> None:
        """Add `n` to the sweep's `key` in `link_counts`."""
        counts = self.link_counts.setdefault(sweep_id, {})
        counts[key] = counts.get(key, 0) + n

    def take(self, parts: list[bytes]) -> None:
        """Apply one reply (its frames as received). Raises WorkerUnavailableError where
        it ends the last try the budget allows (a pool losing the sweep's worker again)."""
        book = self.book
        try:
            msg, _ = decode(parts)
        except VersionMismatchError as err:  # a reply in another version: the same as refused
            self._on_mismatch(err.peer_version, "", str(err))
            return
        except WireError as err:
            log.warning("bad_reply", error=str(err))
            return
        if isinstance(msg, Error) and msg.code == "bad_version":
            if not book.in_flight:
                self.refusal = msg  # the answer to ping's hello
            self._on_mismatch(peer_version(msg), msg.worker, msg.message)
            return
        if isinstance(msg, Error) and msg.code == "no_worker":
            # The broker is up but has no worker: not progress, so the budget still runs,
            # but the next try comes after a backoff rather than the whole timeout (a learn's
            # end: a minute), so a worker that rejoins (restarted by systemd) is used at once.
            book.tried(
                "broker",
                f" (broker {self._endpoint()}: no worker available; it said: {msg.message})",
            )
            if not book.in_flight:
                self.refusal = msg  # the answer to ping's hello: said there
            if book.deadline is not None:
                retry_s = min(BUSY_BACKOFF_S * 2**book.failures, book.timeout_s)
                book.deadline = min(book.deadline, time.monotonic() + retry_s)
            return
        if isinstance(msg, Error) and msg.sweep_id is None:
            # Refused before the worker could read whose it was (too_large, bad_version ...):
            # not progress either; the worker answers in order, so it is the oldest request.
            self._on_refusal(msg)
            return
        if isinstance(msg, Welcome):
            book.progress()
            self.welcome, self.max_image_bytes = msg, msg.max_image_bytes
            return
        sweep_id = getattr(msg, "sweep_id", None)
        st = book.open.get(sweep_id) if sweep_id is not None else None
        if st is None:
            return  # a late answer for a sweep already finished or abandoned
        if is_progress(msg, st):
            book.progress()
            st.progressed = True
        if not (isinstance(msg, Error) and msg.code == BUSY):
            st.busy = 0
        if isinstance(msg, DecisionMsg | Stored):
            was_waited = book.in_flight.pop((msg.sweep_id, msg.seq), None) is not None
            if msg.seq not in st.acked:
                st.acked[msg.seq] = msg
                if isinstance(msg, DecisionMsg):  # learn acks are progress, not decisions
                    self.new.append(msg)
            if was_waited:
                book.arm()
        elif isinstance(msg, Final):
            book.in_flight.pop((msg.sweep_id, END), None)
            book.arm()
            if st.final is None:
                st.final = msg
                if not self.keep_final_spool:
                    book.spool.drop(msg.sweep_id)
                log.info(
                    "sweep_final",
                    sweep=msg.sweep_id,
                    worker=msg.worker,
                    best=msg.decision.best_place if msg.decision else None,
                )
        elif isinstance(msg, Error):
            self._on_error(msg, st)

    def _on_mismatch(self, version: int | None, worker: str, said: str) -> None:
        """The peer speaks protocol `version`: every open sweep not answered fails with it,
        at once (retrying, as for a worker away, would never be answered)."""
        book = self.book
        err = ProtocolMismatchError(self._endpoint(), version, worker, said)
        self.mismatch = err
        log.error(
            "protocol_mismatch",
            endpoint=err.endpoint,
            peer_version=version,
            this_version=PROTOCOL_VERSION,
            worker=worker,
            said=said,
        )
        for sweep_id, st in book.open.items():
            if st.final is None and st.error is None:
                st.error = err
                book.forget(sweep_id)

    def _on_refusal(self, err: Error) -> None:
        """An error naming no sweep: the answer to the oldest request in flight."""
        book = self.book
        if not book.in_flight:
            self.refusal = err  # ping's hello, or a reply to nothing: said or logged there
            log.warning("refused", code=err.code, error=err.message, worker=err.worker)
            return
        sweep_id, seq = next(iter(book.in_flight))
        st = book.open.get(sweep_id)
        if st is None:  # cannot be: a sweep's requests go with it
            del book.in_flight[(sweep_id, seq)]
            book.arm()
            return
        self._on_error(
            err.model_copy(update={"sweep_id": sweep_id, "seq": None if seq == END else seq}), st
        )

    def _on_error(self, err: Error, st: SweepState) -> None:
        book = self.book
        assert err.sweep_id is not None
        item = (err.sweep_id, END if err.seq is None else err.seq)
        if item not in book.in_flight:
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
                book.forget(err.sweep_id)
                return
            start = err.expected_seq if err.code == "out_of_order" and err.expected_seq else 0
            book.forget(err.sweep_id)
            todo = book.requeue(err.sweep_id, st, start)
            self.count(err.sweep_id, "frames_replayed", todo - (st.frame_count is not None))
            log.warning(
                "replay",
                sweep=err.sweep_id,
                code=err.code,
                from_seq=start,
                frames=todo,
                worker=err.worker,
            )
            if stalled and err.code == "unknown_sweep" and err.worker == BROKER:
                book.tried("broker", f" (broker {self._endpoint()}: {err.message})")
                book.failed_try()
            return
        what = "end" if err.seq is None else f"frame {err.seq}"
        # the worker's reason first: robotctl jobs shows a reason's first 80 characters,
        # which the worker's name and the sweep's 32-digit id took
        st.error = OffloadError(
            f"{err.code}: {err.message} (worker {err.worker} rejected {what} of sweep "
            f"{err.sweep_id})"
        )
        book.forget(err.sweep_id)

    def _on_busy(self, err: Error, st: SweepState, item: Item) -> None:
        """The worker could not take `item` yet (its database locked) and holds the sweep:
        the same request again after a backoff, `retries` times in a row at most."""
        book = self.book
        del book.in_flight[item]
        book.arm()
        st.busy += 1
        what = "end" if item[1] == END else f"frame {item[1]}"
        if st.busy > book.retries:
            st.error = WorkerBusyError(
                f"worker {err.worker} was busy for the {what} of sweep {err.sweep_id} "
                f"{st.busy} times in a row: {err.message}",
                "the sweep is kept (spooled here, held there): try it again later",
            )
            st.parked = item
            book.forget(item[0])
            return
        wait_s = min(BUSY_BACKOFF_S * 2 ** (st.busy - 1), book.timeout_s)
        book.retry_later(item, wait_s)
        log.warning("worker_busy", sweep=item[0], what=what, retry_in_s=wait_s, attempt=st.busy)
