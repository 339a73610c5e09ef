"""Why a job's offload worker could not be reached: the job's error for a try that found no
worker (`unavailable`), and the link check robotd makes within the wait before the next try
(`why_unreachable`), for robotctl and the log to say more than "no answer"."""

from __future__ import annotations

from typing import Any

import structlog

from offload.sweep_state import SILENT_HINT
from robotd.errors import RobotdError, WorkerBusyError, WorkerUnavailableError
from robotd.settings import Settings

log = structlog.get_logger("robotd")
# A job waiting for its worker checks why the link failed within its wait: up to this long,
# and not at all in a wait shorter than MIN_LINK_CHECK_S (a connection takes a few ms)
LINK_CHECK_S = 2.0
MIN_LINK_CHECK_S = 0.2


def unavailable(s: Settings, err: WorkerUnavailableError) -> str:
    """Why a try found no worker, as the job's error: a busy worker's reason, else the
    client's, and over CURVE, where the try's last connection heard nothing, the key
    settings to check. It is the try's own: where its last connection was answered (a pool
    broker without a worker, a worker that took the keys and dropped the connection) the
    keys matched, and no hint of an earlier try's silence is kept."""
    if isinstance(err, WorkerBusyError):
        # It answered: its database was locked. The sweep is kept (spooled here, held
        # there), so the job is retried like one whose worker is away; no key hint.
        return f"offload worker busy: {err.reason}"
    if s.worker.insecure or err.hint != SILENT_HINT:
        return f"offload worker unavailable: {err}"
    # A CURVE key that does not match looks just like a worker that is down: the
    # handshake fails without a word to either side. This hint names the settings, so
    # it replaces the client's general one.
    return f"offload worker unavailable: {err.reason}; is `offload serve` running there?" + (
        _key_hint(s)
    )


def _key_hint(s: Settings) -> str:
    return (
        " If it is, check worker.server_public_key "
        f"({s.worker.server_public_key}) matches the worker's worker.key and that "
        "the worker authorises this robot's key (offload keys add); behind a pool broker "
        "both are the broker's (its host's keys folder)"
    )


# what the link check finds where no key was tried: nothing listening, no such host, a
# pool broker without workers
NOT_THERE = frozenset({"no_listener", "no_host", "no_worker"})


def with_link(s: Settings, error: str, link: list[dict[str, Any]]) -> str:
    """A try's error once the link check is in (`why_unreachable`): without its key hint
    where the check found no endpoint that could have refused a key, so that robotctl
    does not send the lab to its keys while the check says nothing listens."""
    if link and all(r["kind"] in NOT_THERE for r in link):
        return error.removesuffix(_key_hint(s))
    return error


def why_unreachable(s: Settings, budget_s: float) -> list[dict[str, Any]]:
    """Why each endpoint that did not answer did not (robotd.workercheck: a key not
    authorised, nothing listening ...), checked within the wait before a job's next
    try, for the lab to read in robotctl and the log instead of only "no answer";
    [] where the wait is too short to check, or the check itself failed (logged)."""
    if budget_s < MIN_LINK_CHECK_S:
        return []
    from robotd.workercheck import check_workers

    try:
        reports = check_workers(s, min(LINK_CHECK_S, budget_s))
    except RobotdError as err:  # a key file unreadable now: the job waits and retries
        log.warning("link_check_failed", error=str(err))
        return []
    return [{k: r[k] for k in ("endpoint", "kind", "error")} for r in reports if not r["ok"]]
