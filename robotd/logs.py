"""robotd's logging: the project's one structlog set-up (offload.logs), aimed at stdout.

JSON lines to stdout under systemd (journald keeps them; detected by $JOURNAL_STREAM or stdout
not being a terminal), readable console output in a terminal. Job and sweep ids are bound with
structlog.contextvars, so every line a job logs carries them. `extra` processors (robotd copies
each line to its event stream for `robotctl logs`) run just before rendering.
"""

from __future__ import annotations

import os
import sys
from typing import Any, TextIO

import structlog

from offload.logs import configure_logging


def want_json(fmt: str, stream: TextIO) -> bool:
    """Whether `fmt` ("auto", "json", "console") means JSON for `stream`."""
    if fmt != "auto":
        return fmt == "json"
    return bool(os.environ.get("JOURNAL_STREAM")) or not stream.isatty()


def configure(
    fmt: str = "auto",
    level: str = "info",
    stream: TextIO | None = None,
    extra: list[structlog.typing.Processor] | None = None,
) -> None:
    """Configure structlog for this process (call once, in main())."""
    out = stream or sys.stdout
    configure_logging(level, json=want_json(fmt, out), stream=out)
    if extra:
        processors = list(structlog.get_config()["processors"])
        structlog.configure(processors=[*processors[:-1], *extra, processors[-1]])


def job_summary(job: Any, elapsed_s: float) -> None:
    """The one `job_summary` line a job logs at its end (a robotd.jobs.Job)."""
    r = job.result or {}
    d = r.get("decision") or {}
    fields = dict(
        state=job.state,
        elapsed_s=round(elapsed_s, 2),
        error=job.error,
        frames=r.get("frames"),
        frames_saved=r.get("frames_saved"),
        stopped_early=r.get("stopped_early"),
        best_place=d.get("best_place"),
        ratio=d.get("ratio"),
        status=d.get("status"),
        attempts=job.attempts,
        interruptions=job.interruptions,
    )
    structlog.get_logger("robotd").info(
        "job_summary", **{k: v for k, v in fields.items() if v is not None}
    )
