"""robotctl's rich console: one whose closed output (`robotctl sweep --full | head -1`,
its reader gone) raises BrokenPipeError to robotctl, which exits 141 as its --json output
does. rich's own Console.on_broken_pipe raises SystemExit(1): robotctl exited 1, the code
of a failed job, saying nothing, while robotd went on turning the robot.
"""

from __future__ import annotations

import errno

from rich.console import Console


class OutputConsole(Console):
    """A rich Console whose write to a closed pipe raises BrokenPipeError."""

    def on_broken_pipe(self) -> None:
        self.quiet = True  # nothing more is drawn on a pipe nobody reads
        raise BrokenPipeError(errno.EPIPE, "robotctl's output was closed")
