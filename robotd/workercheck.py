"""`robotctl worker`'s check of the link to each of worker.endpoints: a short-lived client of
its own per endpoint (offload.linkcheck, which tells why one did not answer), never the job
loop's, with this robot's keys and heartbeats; the endpoints are checked at once, so the
check takes about `timeout_s` however many there are."""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from offload.linkcheck import LinkReport, check_link
from robotd.main import link_security
from robotd.settings import Settings

MAX_TIMEOUT_S = 60.0


def check_workers(s: Settings, timeout_s: float) -> list[dict[str, Any]]:
    """Each endpoint's LinkReport as a dict, in the settings' order. Raises ValueError for
    a timeout outside (0, MAX_TIMEOUT_S], ConfigError naming a key file now unreadable."""
    if not 0 < timeout_s <= MAX_TIMEOUT_S:
        raise ValueError(f"timeout_s must be in (0, {MAX_TIMEOUT_S:g}], got {timeout_s}")
    security = link_security(s)
    endpoints = list(s.worker.endpoints)
    with ThreadPoolExecutor(len(endpoints), thread_name_prefix="workercheck") as pool:
        reports = list(pool.map(lambda ep: check_link(ep, timeout_s, **security), endpoints))
    return [_with_setting(s, r).to_dict() for r in reports]


def _with_setting(s: Settings, r: LinkReport) -> LinkReport:
    """The report, a failed handshake's error naming the setting to check."""
    if r.kind != "handshake_failed":
        return r
    if s.worker.insecure:
        hint = (
            "worker.insecure is true here: a worker serving with --keys takes no insecure "
            "robot (give worker.server_public_key and worker.client_key, or serve it --insecure)"
        )
    else:
        # where no forwarder stands between: a closed handshake is a key or CURVE mismatch
        hint = (
            f"check that worker.server_public_key ({s.worker.server_public_key}) is that "
            "worker's worker.key, and that it does not serve --insecure (or, behind a "
            "forwarder such as an SSH tunnel, that its far end is up)"
        )
    return dataclasses.replace(r, error=f"{r.error}; {hint}")
