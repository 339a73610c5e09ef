"""How a running job is stopped from outside: the abort flag and the error it raises.

The daemon's `stop`, `cancel` and `shutdown` set the flag (`Abort.set`) from the control
server's threads or the signal handler; the executor reads it between steps (`Abort.check`,
which raises `Aborted`) and waits on its event while the robot settles, so a stop ends a
settle at once. Only a shutdown's abort is `resumable`: that job resumes at the next start,
where a stopped or cancelled one ends as cancelled.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

from robotd.errors import JobError


class Aborted(JobError):
    """The job was stopped from outside: `robotctl stop`, cancel, or shutdown."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass
class Abort:
    """Set by the control thread (stop, cancel, shutdown); read by the executor.
    `resumable` is True only for a shutdown's abort (the job resumes at the next start):
    a stop or cancel is kept over a shutdown that follows it, and wins over one before."""

    event: threading.Event = field(default_factory=threading.Event)
    reason: str = ""
    resumable: bool = False

    def set(self, reason: str, resumable: bool = False) -> None:
        if self.event.is_set() and (resumable or not self.resumable):
            return  # the first reason stands, unless a stop comes after a shutdown
        self.reason, self.resumable = reason, resumable
        self.event.set()

    def clear(self) -> None:
        self.reason, self.resumable = "", False
        self.event.clear()

    def check(self) -> None:
        if self.event.is_set():
            raise Aborted(self.reason or "aborted")
