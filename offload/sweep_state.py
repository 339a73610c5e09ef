"""The robot-side client's book of its open sweeps: each sweep's state, their requests
(queued, in flight, waiting out a busy backoff), the reply deadline, and the tries.

Tries: a try that brings no new answer is one that ends by its reply timeout, by a dropped
connection, by a pool broker's `no_worker`, or by a pool worker lost again before the
sweep moved on (offload.replies); the answers a replay gets again are not new, nor are
the `unknown_sweep` and `out_of_order` that start one (`is_progress`). After `retries`
such tries in a row, WorkerUnavailableError; any new answer starts the count again.
The error says what the last try heard (`note`, `heard`: a broker without a worker, a
connection that took the keys and dropped) and only then what to check: a try that heard
nothing asks whether the worker runs and holds this robot's key (SILENT_HINT), one that
was answered does not send the lab to the keys it got past, nor does one whose TCP
connection was accepted and whose handshake was still under way (a slow link, a dead
path, a worker stopped: a key refused fails the handshake at once), or one answered
after a handshake that took longer than the reply timeout (a slow link).
A replay puts the sweep's spooled frames, then its end if it was asked for, ahead of
everything else (`requeue`); a sweep replayed more than MAX_REPLAYS times fails.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

from pydantic import ValidationError

from offload.protocol import DecisionMsg, Encoding, Error, Final, Frame, Mode, Stored
from offload.spool import Spool
from robotd.errors import (
    ConfigError,
    OffloadError,
    ProtocolError,
    WorkerBusyError,
    WorkerUnavailableError,
    field_errors,
)
from robotd.words import counted

END = -1  # the request (sweep, END) is the sweep's end message
MAX_REPLAYS = 10  # per sweep: a worker that keeps forgetting it is a bug, not a glitch
Ack = DecisionMsg | Stored
Item = tuple[str, int]  # (sweep_id, seq or END)
# The hint of a WorkerUnavailableError whose last try heard nothing: a CURVE key that does
# not match is silent too (robotd replaces it with the settings to check)
SILENT_HINT = "is `offload serve` running there, and does it hold this robot's key?"
_HEARD_HINT = {
    "broker": "",  # its `no_worker` message (in the note) says what to do
    "dropped": "it took this robot's key at the handshake, then dropped the connection: "
    "did it crash or restart? (its log says)",
    # a TCP connection accepted whose handshake never ended: a key refused ends it at once
    "handshake": "a slow link (a CURVE handshake takes about four round trips: with a round "
    "trip near timeout_s, robotd's worker.reply_timeout_s, raise it), a network path that "
    "passes nothing on (a Wi-Fi dead zone behind a forwarder or tunnel that accepted the "
    "connection), or a worker stopped (SIGSTOP); not the keys, which fail a handshake at once",
    "slow": "the link is slow: a reply takes a round trip at least (about a quarter of the "
    "handshake's time); give timeout_s, robotd's worker.reply_timeout_s, more than that",
}


@dataclass
class SweepState:
    """One open sweep: what it is, the answers it got and how its tries went."""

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

    def frame(
        self,
        sweep_id: str,
        seq: int,
        heading_deg: float,
        odometry: tuple[float, float, float] | None,
        capture_time: float | None,
        encoding: str,
        *,
        nbytes: int,
        width: int,
        height: int,
    ) -> Frame:
        """The header of this sweep's frame `seq`; ProtocolError naming the field that
        is wrong (one line, not pydantic's layout)."""
        try:
            return Frame(
                sweep_id=sweep_id,
                seq=seq,
                mode=self.mode,
                place=self.place,
                visit=self.visit,
                heading_deg=float(heading_deg),
                odometry=None
                if odometry is None
                else (float(odometry[0]), float(odometry[1]), float(odometry[2])),
                capture_time=time.time() if capture_time is None else capture_time,
                # Frame validates it: a bad encoding is a ValidationError, raised below.
                encoding=cast(Encoding, encoding),
                width=width,
                height=height,
                nbytes=nbytes,
            )
        except ValidationError as err:
            raise ProtocolError(
                f"frame {seq} of sweep {sweep_id}: {field_errors(err, plain=True)}"
            ) from err


def is_progress(msg: object, st: SweepState) -> bool:
    """Whether a reply of sweep `st` is news. A replay's repeated answers and the
    `unknown_sweep` or `out_of_order` that start one are not: a worker that dies on the
    same frame every time (restarted each time) would otherwise reset the tries for ever."""
    if isinstance(msg, DecisionMsg | Stored):
        return msg.seq not in st.acked
    if isinstance(msg, Final):
        return st.final is None
    return not (isinstance(msg, Error) and msg.code in ("unknown_sweep", "out_of_order"))


class SweepBook:
    """The open sweeps by id, their requests and the tries in a row without a new answer.

    A request in flight waits `timeout_s` for its reply (an end its own timeout, but only
    while `up()` says a connection is up); a replay reads the frames from `spool`;
    `endpoints` are named in the unavailable error. ConfigError unless `timeout_s` > 0
    (0 would reconnect at every wait) and `retries` >= 0.
    """

    def __init__(
        self,
        spool: Spool,
        endpoints: list[str],
        timeout_s: float,
        retries: int,
        up: Callable[[], bool],
    ) -> None:
        if not timeout_s > 0 or retries < 0:
            raise ConfigError(
                f"offload client: timeout_s ({timeout_s:g}) must be > 0 and retries "
                f"({retries}) >= 0"
            )
        self.spool = spool
        self.endpoints = endpoints
        self.timeout_s = timeout_s
        self.retries = retries
        self._up = up
        self.open: dict[str, SweepState] = {}
        self.outbox: deque[Item] = deque()
        self.in_flight: dict[Item, float] = {}  # item -> its timeout_s, oldest first
        self.later: list[tuple[float, Item]] = []  # (when, item): sent again after a busy
        self.deadline: float | None = None  # no reply by then: reconnect and resend
        # tries in a row that brought no new answer: timeouts, dropped connections and workers
        # a broker lost; answers that only repeat (a replay's) do not reset it
        self.failures = 0
        self.note = ""  # why the last try failed, for the error message
        # what the last try heard: "" nothing, "broker" a pool broker's answer, "dropped" a
        # connection that took the keys and dropped; with `note`, reset after each try
        self.heard = ""
        # since when the client waits for a new answer: the last new answer, or the first
        # request after one (for robotctl status, read from another thread: `waiting`)
        self.since_s = time.monotonic()

    @property
    def idle(self) -> bool:
        """Nothing queued, in flight or waiting out a backoff."""
        return not self.in_flight and not self.outbox and not self.later

    def state(self, sweep_id: str) -> SweepState:
        """The open sweep `sweep_id`; OffloadError if it is not open."""
        try:
            return self.open[sweep_id]
        except KeyError:
            raise OffloadError(f"sweep {sweep_id} is not open (start_sweep or resume)") from None

    def raise_if_failed(self, st: SweepState) -> None:
        """Raise the sweep's error, if it has one."""
        err = st.error
        if err is None:
            return
        if isinstance(err, WorkerBusyError) and st.parked is not None:
            # Not the sweep's end: the worker holds it and the spool too, so the next call
            # (or robotd's retry of the job) sends the request again with a fresh budget.
            sweep_id, seq = st.parked
            st.error, st.busy, st.parked = None, 0, None
            self.requeue(sweep_id, st, seq)
        raise err

    # --- tries --------------------------------------------------------------------------
    def progress(self) -> None:
        """A new answer: the tries start again."""
        self.failures, self.note, self.heard = 0, "", ""
        self.since_s = time.monotonic()

    def waiting(self) -> dict[str, Any] | None:
        """While requests wait for the worker: how many, for how long without a new answer
        (s), and the tries failed so far of those allowed; None with nothing to wait for.
        Plain reads, so another thread (robotd's status) may call it mid-wait."""
        unanswered = len(self.in_flight) + len(self.outbox) + len(self.later)
        if not unanswered:
            return None
        return {
            "unanswered": unanswered,
            "silent_s": round(max(0.0, time.monotonic() - self.since_s), 1),
            "failed_tries": self.failures,
            "tries": self.retries + 1,
            # a sweep's end: the worker may work on it long (a learn stores the visit)
            "end": any(seq == END for _, seq in list(self.in_flight)),  # list(): one C call
        }

    def failed_try(self) -> None:
        """Count a try that brought no new answer; WorkerUnavailableError past `retries`."""
        self.failures += 1
        if self.failures > self.retries:
            # a try ends by its reply timeout, a dropped connection or a pool without worker
            raise self.unavailable(
                f"{counted(self.failures, 'try', 'tries')} in a row without a new answer, "
                f"{self.timeout_s:g} s "
                "a reply timeout"
            )
        # the next try says what it hears: an earlier try's is not its error
        self.note, self.heard = "", ""

    def tried(self, heard: str, note: str) -> None:
        """What this try heard (`heard`: "broker", "dropped", "handshake" under way,
        "slow" link), said in its error as `note`."""
        self.heard, self.note = heard, note

    def unavailable(self, detail: str) -> WorkerUnavailableError:
        """The error of tries that brought no new answer (`detail`), saying what the last
        one heard and a hint fitting it (module docstring)."""
        return WorkerUnavailableError(
            f"no offload worker answered at {', '.join(self.endpoints)} ({detail}){self.note}",
            _HEARD_HINT.get(self.heard, SILENT_HINT),
        )

    # --- requests -----------------------------------------------------------------------
    def sent(self, item: Item, timeout_s: float) -> None:
        """`item` went out and waits `timeout_s` for its reply."""
        if not self.in_flight and not self.failures:
            self.since_s = time.monotonic()  # the first request after an answer, or idle
        waiting = bool(self.in_flight) and self.deadline is not None
        self.in_flight[item] = timeout_s
        # The reply clock runs from the first request unanswered (or the last reply), not
        # from the last one sent: restarted at every send, it ran out only once the window
        # was full, so a worker answering nothing (a robot revoked) was seen 12 s into a
        # sweep, not 5. An end's own, longer wait starts when it is sent.
        if not waiting or timeout_s > self.timeout_s:
            self.arm()

    def arm(self) -> None:
        """Set the reply deadline for what is in flight (none: no deadline)."""
        # The reply clock restarts on every reply, so a slow but working worker is fine.
        # An end's long timeout is for a worker working on it: with no connection up (the
        # worker gone, not back yet, or its handshake not done) none is, and the frame
        # timeout applies until one is. A handshake under way when that runs out is a try
        # but is not cut (offload.client `_timed_out`).
        if not self.in_flight:
            self.deadline = None
            return
        wait_s = max(self.in_flight.values()) if self._up() else self.timeout_s
        self.deadline = time.monotonic() + wait_s

    def resend_unanswered(self) -> int:
        """Queue everything in flight again, oldest first, ahead of the rest (a new
        connection: workers answer repeats idempotently); returns how many."""
        resend = sorted(self.in_flight, key=lambda it: (it[0], it[1] if it[1] >= 0 else 1 << 30))
        self.outbox.extendleft(reversed(resend))
        self.in_flight.clear()
        self.deadline = None
        return len(resend)

    def release_due(self) -> None:
        """Queue the requests whose busy backoff is over, first, as they went before."""
        now = time.monotonic()
        due = [it for when, it in self.later if when <= now]
        if due:
            self.later = [(when, it) for when, it in self.later if when > now]
            self.outbox.extendleft(reversed(due))

    def retry_later(self, item: Item, wait_s: float) -> None:
        """Send `item` again `wait_s` from now (a busy worker's backoff)."""
        self.later.append((time.monotonic() + wait_s, item))
        self.later.sort()

    def requeue(self, sweep_id: str, st: SweepState, start: int) -> int:
        """Queue the sweep's spooled frames from seq `start` (END: none), then its end if
        it was asked for, ahead of everything else; returns how many."""
        todo = [(sweep_id, s) for s in self.spool.seqs(sweep_id) if start != END and s >= start]
        if st.frame_count is not None:
            todo.append((sweep_id, END))
        self.outbox.extendleft(reversed(todo))
        self.arm()
        return len(todo)

    def forget(self, sweep_id: str) -> None:
        """Drop a sweep's queued, waiting and in-flight requests (their late replies are
        ignored)."""
        self.outbox = deque(it for it in self.outbox if it[0] != sweep_id)
        self.later = [(when, it) for when, it in self.later if it[0] != sweep_id]
        for it in [it for it in self.in_flight if it[0] == sweep_id]:
            del self.in_flight[it]
        self.arm()
