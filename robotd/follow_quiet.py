"""A followed job's worker gone quiet, as robotd's status knows it (robotd.progress uses it).

While the worker does not answer, robotd sends no event: the sweep waits in the offload
client through its link tries (`worker.retries` + 1 of `worker.reply_timeout_s`, 20 s by
default) before the job's `job_waiting`. `robotctl status` says it from 2 s in
(`worker.unanswered`, robotd.commands); a follower asks status for it about once a second
on a connection of its own and says the same, on the live line or as a line when piped,
then that the worker answers again. Status is advisory here: where it cannot be read the
follower goes on following the job's events, saying nothing of it.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from robotd.control_client import ControlClient
from robotd.status_view import worker_quiet

POLL_S = 1.0  # how often a follower asks status while it follows a sweep
STATUS_TIMEOUT_S = 2.0  # a status that does not come within this is skipped, not waited on


class WorkerQuiet:
    """The followed job `job_id`'s worker silence, from robotd's status at `socket` (None:
    none is read). `poll()` asks status at most every POLL_S and returns the lines to print
    (piped); `note` is the live line's words ("" while the worker answers). Call `answered()`
    on a decision event of the job and `waiting()` on its `job_waiting`."""

    def __init__(
        self,
        socket: Path | None,
        job_id: int,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._socket, self.job_id, self._clock = socket, job_id, clock
        self._client: ControlClient | None = None
        self._next_s = 0.0
        self.note = ""
        self._quiet: dict[str, Any] | None = None  # the silence said, while it lasts
        self._last: dict[str, Any] | None = None  # unanswered at the last poll, job running
        self._last_s = 0.0  # when (clock)
        self._since_s: float | None = None  # since when no answer came (clock)
        self._away = False  # job_waiting said it: the next answer is news too

    def poll(self) -> list[str]:
        """Ask robotd's status if POLL_S has passed; the lines a piped follower prints."""
        now = self._clock()
        if self._socket is None or now < self._next_s:
            return []
        self._next_s = now + POLL_S
        try:
            if self._client is None:
                self._client = ControlClient(self._socket, timeout_s=STATUS_TIMEOUT_S)
            r = self._client.request({"cmd": "status"})
        except (ConnectionError, TimeoutError, OSError, ValueError):
            # robotd away or slow: the event stream says what becomes of the job
            self.close()
            return []
        job = r.get("job") if r.get("ok") else None
        if not job or job.get("id") != self.job_id:
            return []  # queued, between attempts (job_waiting said it), or ended
        return self.saw((r.get("worker") or {}).get("unanswered"))

    def saw(self, u: dict[str, Any] | None) -> list[str]:
        """Take status's `worker.unanswered` of the running job; the lines to print."""
        last, self._last, self._last_s = self._last, u, self._clock()
        words = worker_quiet(u)
        if words.startswith("NO ANSWER") and u is not None:
            new_try = self._quiet is None or self._quiet["failed_tries"] != u["failed_tries"]
            if self._since_s is None:
                self._since_s = self._clock() - u["silent_s"]
            self._quiet = u
            self.note = _short(u)
            # a line when it starts and at each new link try, not one a second
            return [f"job {self.job_id}: {words}"] if new_try else []
        self.note = words  # the sweep's end the worker is on: the live line only
        # an answer: nothing left unanswered, or the silence counted from later again (the
        # client's clock restarts at an answer only; job_waiting reset `last`: a new link)
        said = self._quiet is not None or self._away
        if said and last is not None and (u is None or u["silent_s"] < last["silent_s"]):
            return self.answered()
        return []

    def answered(self) -> list[str]:
        """The job had an answer (a decision came): the line saying so, where the worker
        was said to be quiet or away."""
        if self._quiet is None and not self._away:
            return []
        was = None if self._since_s is None else self._clock() - self._since_s
        self._quiet, self._away, self._since_s, self.note = None, False, None, ""
        return [
            f"job {self.job_id}: the worker answers again"
            + ("" if was is None else f" (after {was:.0f} s without an answer)")
        ]

    def waiting(self) -> None:
        """The job waits for its worker (job_waiting, which says why): the silence so far
        is said there; an answer after it is news (said with the whole time without one),
        and the link's tries count again from the job's next attempt."""
        if self._since_s is None and self._last is not None:
            # gone before its silence was news (short link tries): since the last answer
            self._since_s = self._last_s - self._last["silent_s"]
        self._away, self._quiet, self._last, self.note = True, None, None, ""

    def close(self) -> None:
        if self._client is not None:
            with contextlib.suppress(OSError):
                self._client.close()
            self._client = None


def _short(u: dict[str, Any]) -> str:
    """The live line's words of a worker's silence, what matters first (a narrow terminal
    cuts the end); the piped line and status name the endpoint and what follows."""
    return f"NO ANSWER for {u['silent_s']:.0f} s (link try {u['failed_tries'] + 1} of {u['tries']})"
