"""One structlog setup for every process (offload worker, pool broker, robotd).

Call `configure_logging()` once in `main()`: a coloured console on a terminal, one JSON
object per line otherwise (systemd's journal, log shippers). Bind ids as context with
``structlog.contextvars.bind_contextvars(sweep=...)``.
"""

from __future__ import annotations

import logging
import sys
from typing import TextIO

import structlog

from robotd.errors import ConfigError

LEVELS = {
    "debug": logging.DEBUG,
    "info": logging.INFO,
    "warning": logging.WARNING,
    "error": logging.ERROR,
}


def configure_logging(
    level: str = "info", json: bool | None = None, stream: TextIO | None = None
) -> None:
    """Configure structlog; `json=None` picks JSON unless `stream` is a terminal. Raises
    ConfigError naming `level` unless it is debug, info, warning or error."""
    if level.lower() not in LEVELS:
        raise ConfigError(f"log level {level!r}: expected one of {', '.join(LEVELS)}")
    out = stream or sys.stderr
    if json is None:
        json = not out.isatty()
    renderer: structlog.typing.Processor = (
        structlog.processors.JSONRenderer() if json else structlog.dev.ConsoleRenderer()
    )
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.StackInfoRenderer(),
            # The console renderer formats exceptions itself (prettier); JSON needs text.
            *([structlog.processors.format_exc_info] if json else []),
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(LEVELS[level.lower()]),
        logger_factory=structlog.PrintLoggerFactory(out),
        cache_logger_on_first_use=True,
    )
