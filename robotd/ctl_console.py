"""robotctl's rich console: one whose closed output (`robotctl sweep --full | head -1`,
its reader gone) raises BrokenPipeError to robotctl, which exits 141 as its --json output
does. rich's own Console.on_broken_pipe raises SystemExit(1): robotctl exited 1, the code
of a failed job, saying nothing, while robotd went on turning the robot.

Not on a terminal (a pipe, ssh without a tty, cron) rich lays its output out for 80
columns, or $COLUMNS, and a table wider than that wraps each row onto more lines:
`robotctl jobs | wc -l` counted two lines a job. There, unless $COLUMNS says otherwise,
a console made `unbounded_when_piped` is as wide as its widest line (PIPED_WIDTH): one line
a row, for grep, wc and awk.
"""

from __future__ import annotations

import errno
import os
from typing import Any

from rich.console import Console

PIPED_WIDTH = 10_000  # columns: wider than any row, and a table is only as wide as its rows


class OutputConsole(Console):
    """A rich Console whose write to a closed pipe raises BrokenPipeError; with
    `unbounded_when_piped`, PIPED_WIDTH columns wide where its output is not a terminal and
    neither `width` nor $COLUMNS is given."""

    def __init__(self, *args: Any, unbounded_when_piped: bool = False, **kw: Any) -> None:
        super().__init__(*args, **kw)
        if (
            unbounded_when_piped
            and kw.get("width") is None
            and not self.is_terminal
            and not os.environ.get("COLUMNS")
        ):
            self.width = PIPED_WIDTH

    def on_broken_pipe(self) -> None:
        self.quiet = True  # nothing more is drawn on a pipe nobody reads
        raise BrokenPipeError(errno.EPIPE, "robotctl's output was closed")
