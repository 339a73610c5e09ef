"""Building an offload worker's replies: an error for what went wrong, a decision as the
wire carries it.

An exception answering a request becomes an `error` reply (`reply_for`): a `WireError`
is the request's fault and answers its own code (a `bad_version` in the requester's own
protocol version, with only the fields every version's error has, so an older robot reads
it); a `RobotdError` is the database or vision refusing (`busy` for a while: another
process holds the database's write lock, or the disk holding it is full; else
`db_error`); anything else is a bug, answered `internal` and logged with its traceback,
and the worker goes on serving. A vision Decision becomes the wire's DecisionFields
(`decision_fields`). The worker (offload.worker) and its learn ends (offload.learn_ends)
answer with these.
"""

from __future__ import annotations

from typing import Any, cast

import msgpack
import structlog

from offload.codec import VersionMismatchError, WireError, pack
from offload.learn_store import passes
from offload.protocol import DecisionFields, Error, ErrorCode
from robotd.errors import RobotdError

log = structlog.get_logger("offload.worker")

MAX_ERROR_CHARS = 2000  # an error's message may quote the request (field names)
# A decision names at most this many places in `scores` and `ranking` (the best ones), so
# a reply stays far inside MAX_HEADER_BYTES however many places the database holds.
MAX_WIRE_PLACES = 50


def reply_for(worker: str, err: Exception, sweep_id: str | None, seq: int | None) -> bytes:
    """The error reply from `worker` (its name) for an exception answering a request
    (logged)."""
    if isinstance(err, WireError):
        log.warning("rejected", code=err.code, error=str(err), sweep=sweep_id, seq=seq)
        if isinstance(err, VersionMismatchError):
            return version_error(worker, err.peer_version, str(err), sweep_id, seq)
        return error(worker, err.code, str(err), sweep_id, seq)
    if isinstance(err, RobotdError):  # the database or vision refused
        code: ErrorCode = "busy" if passes(err) else "db_error"
        log.error(code, error=str(err), sweep=sweep_id, seq=seq)
        return error(worker, code, str(err), sweep_id, seq)
    # a bug: answer, log it, and keep serving
    log.error("internal_error", sweep=sweep_id, seq=seq, exc_info=err)
    return error(worker, "internal", f"{type(err).__name__}: {err}", sweep_id, seq)


def error(
    worker: str,
    code: Any,
    message: str,
    sweep_id: str | None,
    seq: int | None,
    expected_seq: int | None = None,
) -> bytes:
    """An `error` reply from `worker`, its message cut to MAX_ERROR_CHARS."""
    if len(message) > MAX_ERROR_CHARS:
        message = message[: MAX_ERROR_CHARS - 3] + "..."
    return pack(
        Error(
            code=code,
            message=message,
            sweep_id=sweep_id,
            seq=seq,
            expected_seq=expected_seq,
            worker=worker,
        )
    )


def version_error(
    worker: str, version: int, message: str, sweep_id: str | None, seq: int | None
) -> bytes:
    """A `bad_version` error from `worker` in protocol `version` (the requester's), with
    only the fields an error has had since version 1, so a robot of `version` reads it."""
    header = {
        "v": version,
        "kind": "error",
        "code": "bad_version",
        "message": message[:MAX_ERROR_CHARS],
        "sweep_id": sweep_id,
        "seq": seq,
        "expected_seq": None,
        "worker": worker,
    }
    return cast(bytes, msgpack.packb(header, use_bin_type=True))


def decision_fields(d: Any) -> dict[str, Any]:
    """vision's Decision -> the wire's DecisionFields (plain floats, no numpy scalars), its
    `scores` and `ranking` cut to the best MAX_WIRE_PLACES places."""
    raw = d.model_dump()
    out = {k: raw[k] for k in DecisionFields.model_fields}
    if len(out["scores"]) > MAX_WIRE_PLACES or len(out["ranking"]) > MAX_WIRE_PLACES:
        best = out["ranking"][:MAX_WIRE_PLACES]
        out["ranking"] = best
        out["scores"] = {p: out["scores"][p] for p in best if p in out["scores"]}
    return out
