"""robotctl's exit codes, one table: the constants robotctl returns, the list its --help
epilogs print and the table docs/robotd.md gives (a test holds the docs to it). Also the
words robotctl says when it stops following a job that robotd goes on with (Ctrl-C, or its
output closed), since both codes mean the same for the job.

No rich, no robotd imports: robotctl imports this before anything else, and its `stop`
must start fast.
"""

from __future__ import annotations

import textwrap

OK, FAILED, USAGE, UNREACHABLE, CANCELLED, TIMEOUT, NOT_SURE = 0, 1, 2, 3, 4, 5, 6
INTERRUPTED = 7
CTRL_C = 128 + 2  # 130: a shell's code for a process ended by Ctrl-C (SIGINT)
CLOSED_STDOUT = 128 + 13  # 141: a shell's code for a process killed by SIGPIPE

# (code, meaning), in the order help and the docs list them
EXIT_CODES: tuple[tuple[int, str], ...] = (
    (OK, "done (a localise sweep: sure of the place, or of its area with --stop-on area)"),
    (FAILED, "the job failed, or robotd refused the request (--json: its `code`)"),
    (
        USAGE,
        "usage: a bad argument (a --timeout, --frames or --limit of 0 too), or stdout closed"
        " (`>&-`); nothing was asked of robotd",
    ),
    (UNREACHABLE, "robotd is not reachable or does not answer (`wait`: not within --timeout)"),
    (CANCELLED, "the job was cancelled or stopped"),
    (TIMEOUT, "timed out waiting for the job (--timeout); the job goes on"),
    (
        NOT_SURE,
        "a localise sweep ended without a safe decision: the place is unknown (with"
        " --stop-on area, its area too)",
    ),
    (INTERRUPTED, "robotd stopped during the job, which resumes at robotd's next start"),
    (CTRL_C, "Ctrl-C: robotctl stops following the job; robotd goes on with it"),
    (
        CLOSED_STDOUT,
        "robotctl's output was closed early (its reader, such as `head -1`, went away), as"
        " for a process killed by SIGPIPE; a job it followed goes on",
    ),
)


def epilog() -> str:
    """The exit codes as --help's epilog (for argparse's RawDescriptionHelpFormatter)."""
    width = max(len(str(code)) for code, _ in EXIT_CODES)
    indent = " " * (width + 4)
    lines = [
        textwrap.fill(
            meaning.replace("`", ""),
            width=79,
            initial_indent=f"  {code:>{width}}  ",
            subsequent_indent=indent,
        )
        for code, meaning in EXIT_CODES
    ]
    return "exit codes:\n" + "\n".join(lines)


def markdown_table() -> str:
    """The exit codes as docs/robotd.md's table."""
    rows = [f"| {code} | {meaning} |" for code, meaning in EXIT_CODES]
    return "\n".join(["| exit | meaning |", "| --- | --- |", *rows])


def goes_on(job_id: int) -> str:
    """What robotctl says when it stops following job `job_id` (Ctrl-C, its output
    closed): robotd goes on with the job, and how to stop or follow it."""
    return (
        f"stopped following job {job_id}; robotd goes on with it (robotctl cancel {job_id}"
        f" stops it, robotctl wait {job_id} follows it again)"
    )
