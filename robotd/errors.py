"""The project's one error tree.

Every error the project raises is a RobotdError; each child also inherits the builtin it
resembles, so callers that only know builtins (TimeoutError, ValueError ...) still catch it.
Foreign exceptions are translated at the boundary with ``raise ... from err``.
"""

from __future__ import annotations


class RobotdError(Exception):
    """Base of every error raised by robotd, hal, vision and offload."""


# --- configuration and input -------------------------------------------------------------
class ConfigError(RobotdError, ValueError):
    """A setting is missing, misspelt or out of range; the message names the key."""


class DatasetError(RobotdError, ValueError):
    """Input data is malformed: a dataset or world folder (the message names the offending
    file), or a frame or heading the vision cannot take (an empty, 16-bit or fractional
    image; a NaN heading)."""


class DatabaseError(RobotdError, RuntimeError):
    """The keypoint database or the job store is unusable (schema, corruption, conflict)."""


class DatabaseBusyError(DatabaseError):
    """Another process holds the file locked: unlike a damaged or foreign file, this may
    clear by itself, so it is worth trying again."""


class DiskFullError(DatabaseError):
    """The disk holding the job store (or the keypoint database: vision.db_file.full_error)
    is full: unlike a damaged file, this clears once space is freed, so robotd holds its
    job and goes on (or exits 1, to be started again), the worker answers a learn `busy`,
    and neither says to move the file aside."""


class StorePermissionError(DatabaseError):
    """The job store (or its -wal or -shm companion, or its folder) may not be written by
    the user robotd runs as: a human must fix the permission (exit 2), not move it aside."""


# --- hardware -----------------------------------------------------------------------------
class HalError(RobotdError, RuntimeError):
    """A device failed or refused."""


class HalTimeoutError(HalError, TimeoutError):
    """A device did not answer or finish within the given timeout."""


class DeviceNotFoundError(HalError, FileNotFoundError):
    """The device named by a URL does not exist (no such port or camera)."""


class DeviceBusyError(HalError, PermissionError):
    """The device exists but cannot be opened (busy, or no permission)."""


class SafetyStopError(HalError):
    """Motion was stopped because of an e-stop, a stall or a bumper."""


class UrlError(RobotdError, ValueError):
    """A device or endpoint URL is malformed; the message repeats the expected format."""


# --- protocols ----------------------------------------------------------------------------
class ProtocolError(RobotdError, ValueError):
    """Bytes on a link do not form a valid packet or message."""


class OffloadError(RobotdError, RuntimeError):
    """The offload link failed."""


class WorkerUnavailableError(OffloadError, TimeoutError):
    """No offload worker answered within the retry budget. `reason` says what was tried;
    the message adds a hint for whoever reads it, which a caller that knows more (robotd
    knows its key paths) replaces with its own."""

    def __init__(self, reason: str, hint: str = "") -> None:
        super().__init__(f"{reason}: {hint}" if hint else reason)
        self.reason = reason
        self.hint = hint


class WorkerBusyError(WorkerUnavailableError):
    """The worker answered `busy` (its database locked) to `retries` tries in a row. It still
    holds the sweep, which stays spooled and open in the client: call again later."""


class JobError(RobotdError, RuntimeError):
    """A job could not be queued, run or cancelled. `code` is the control reply's."""

    code = "job"


class NoSuchJobError(JobError, LookupError):
    """robotd holds no job with that id (never queued, or pruned from the history)."""

    code = "no_such_job"


class JobEndedError(JobError):
    """The job has ended already (succeeded, failed or cancelled): there is nothing left to
    cancel."""

    code = "already_ended"


class DiskFullJobError(JobError):
    """A job refused while the disk holding robotd's state is full (until space returns)."""

    code = "disk_full"


def field_errors(err: Exception, plain: bool = False) -> str:
    """A pydantic ValidationError as one line naming each bad field, e.g.
    "sweep.step_dg: unknown key (typo?); seq: Field required". With `plain`, a list item is
    named by its index (``worker.endpoints[0]``) and a validator's own message is given
    without pydantic's "Value error, " in front."""
    lines = []
    for e in err.errors():  # type: ignore[attr-defined]
        if plain:
            key = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in e["loc"])
            key = key.removeprefix(".")
        else:
            key = ".".join(str(p) for p in e["loc"]) or "(top level)"
        if e["type"] == "extra_forbidden":
            msg = "unknown key (typo?)"
        elif plain and e["type"] == "value_error" and "error" in e.get("ctx", {}):
            msg = str(e["ctx"]["error"])
        else:
            msg = e["msg"]
        lines.append(f"{key}: {msg}" if key else msg)
    return "; ".join(lines)
