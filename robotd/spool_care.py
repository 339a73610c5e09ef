"""robotd's housekeeping of the frame spool (offload.spool): the spooled sweeps that no job
will resume, removed so that the spool does not fill the disk with frames nobody reads."""

from __future__ import annotations

import contextlib
from pathlib import Path

import structlog

from offload.spool import Spool
from robotd.errors import JobError
from robotd.jobs import JobStore

log = structlog.get_logger("robotd")


def drop_orphan_spools(spool_dir: Path, store: JobStore) -> list[str]:
    """Remove the spooled sweeps no queued or interrupted job will resume (a crash
    between a job's end and its spool's removal leaves one); returns their ids.
    Anything in the spool not named like a sweep is not robotd's and is left."""
    try:
        spool = Spool(spool_dir)
        keep = store.unfinished_sweeps()
        orphans = [d for d in spool.folders() if d not in keep]
    except OSError as err:
        log.warning("spool_unreadable", spool_dir=str(spool_dir), error=str(err))
        return []
    for sweep_id in orphans:
        spool.drop(sweep_id)
    return orphans


def drop_spools(spool_dir: Path, store: JobStore, job_ids: list[int]) -> None:
    """Remove the spooled frames of sweeps just cancelled while not running (nothing
    will resume them). The loop's client does not hold them: only a running job's."""
    spool = Spool(spool_dir)
    for job_id in job_ids:
        with contextlib.suppress(JobError):
            sweep_id = store.get(job_id).sweep_id
            if sweep_id:
                spool.drop(sweep_id)
