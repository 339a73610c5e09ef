"""A worker serving a database in a folder it cannot write: said once at its start (logged,
and printed by `offload serve`), each learn refused at its first frame saying so, and a
learn stored without a restart once the folder is writable again. The folder made
read-only and writable again by a bind mount in a private mount namespace
(tests/offload/mount_ns.py)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from offload.client import OffloadClient
from robotd.errors import OffloadError
from tests.offload.conftest import H, W, free_port, render, wait_log, wait_welcome
from tests.offload.mount_ns import MountNamespace

READ_ONLY = "is read-only here (its folder or the file cannot be written): learns are refused"


def _learn(c: OffloadClient, sweep: str, frames: list[tuple[float, bytes]]) -> int:
    """A learn of lab/A; the sets stored."""
    c.start_sweep(sweep, "learn", "lab", "A")
    for seq, (h, jpeg) in enumerate(frames):
        c.send_frame(sweep, seq, h, None, jpeg, W, H)
    return int((c.end_sweep(sweep, timeout_s=60).visit or {})["sets"])


def test_a_read_only_database_is_said_at_the_start_and_learns_stored_once_writable(
    tmp_path: Path, taught_db: Path
) -> None:
    """At the start the log's db_read_only and a line on stderr say learns are refused
    until the file is writable; a learn is refused at its first frame saying so; the folder
    made writable, the same running worker stores the next learn."""
    folder = tmp_path / "ro"
    folder.mkdir()
    db = folder / "db.sqlite"
    shutil.copy(taught_db, db)
    frames = render("living_A", [30.0 * i for i in range(6)])
    ep, log = f"tcp://127.0.0.1:{free_port()}", tmp_path / "w.log"
    with MountNamespace(tmp_path / "ns") as ns:
        rc, out = ns.run(
            f"mount --bind '{folder}' '{folder}' && mount -o remount,bind,ro '{folder}'"
        )
        assert 0 == rc, out
        serve = ("-m", "offload.cli", "serve", "--db", str(db), "--bind", ep, "--insecure")
        ns.spawn("exec " + ns.python(*serve, "--json-logs"), log)
        wait_welcome(ep)
        started = log.read_text()
        with OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=10, retries=1) as c:
            with pytest.raises(OffloadError) as refused:
                _learn(c, "s1", frames)
            rc, out = ns.run(f"mount -o remount,bind,rw '{folder}'")
            assert 0 == rc, out
            sets = _learn(c, "s2", frames)
        noticed = wait_log(log, '"db_writable"', 5.0)
    printed = f"offload: warning: {db} {READ_ONLY} until it is writable"
    assert (True, True) == ('"db_read_only"' in started, printed in started), started
    assert f"cannot learn lab/A: {db} {READ_ONLY}" in str(refused.value)
    assert (6, True) == (sets, noticed)
