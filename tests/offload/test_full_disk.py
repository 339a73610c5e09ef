"""A disk that fills up under the keypoint database: a worker's learn answered `busy` naming
the file and kept for the retried end, and every `offload db` write refused in one line
(exit 1), the database left as it was. A real tmpfs filled with dd, in a private mount
namespace (tests/offload/mount_ns.py); without one, SQLite's max_page_count makes the
file full with the same SQLITE_FULL."""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from offload.client import OffloadClient
from offload.codec import decode, encode, pack
from offload.protocol import End, Frame
from offload.worker import Worker
from robotd.errors import WorkerBusyError
from tests.offload.conftest import H, W, free_port, render, run_offload, wait_welcome
from tests.offload.mount_ns import MountNamespace

Frames = list[tuple[float, bytes]]
FULL = "is full: nothing was written (the database is as it was); free space on it"


@pytest.fixture
def ns(tmp_path: Path) -> Iterator[tuple[MountNamespace, Path]]:
    """A namespace with an 8 MB tmpfs mounted at tmp_path/disk (empty here outside)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    with MountNamespace(tmp_path / "ns") as ns:
        rc, out = ns.run(f"mount -t tmpfs -o size=8m tmpfs '{disk}'")
        assert 0 == rc, out
        yield ns, disk


def _fill(ns: MountNamespace, disk: Path) -> None:
    _, out = ns.run(f"dd if=/dev/zero of='{disk}/fill' bs=4k; df '{disk}'")
    assert " 100% " in out, out


def _check(ns: MountNamespace, db: Path) -> tuple[str, int]:
    """SQLite's integrity check of `db` there, and how many visits it holds."""
    code = (
        "import sqlite3, sys; c = sqlite3.connect(sys.argv[1]);"
        "print(c.execute('PRAGMA integrity_check').fetchone()[0],"
        " c.execute('SELECT count(*) FROM visits').fetchone()[0])"
    )
    rc, out = ns.run(ns.python("-c", code, str(db)))
    assert 0 == rc, out
    verdict, visits = out.split()
    return verdict, int(visits)


def test_a_learn_on_a_full_disk_is_busy_naming_the_file_and_stored_once_there_is_room(
    ns: tuple[MountNamespace, Path], tmp_path: Path, learn_frames: dict[str, Frames]
) -> None:
    """The walk: a 36-frame learn whose end meets a full disk is answered busy (the robot
    keeps its spool), naming the file and to free space; nothing of it is stored, and the
    same end once space is freed stores it whole."""
    space, disk = ns
    db, ep = disk / "places.sqlite", f"tcp://127.0.0.1:{free_port()}"
    serve = ("-m", "offload.cli", "serve", "--db", str(db), "--bind", ep, "--insecure")
    space.spawn("exec " + space.python(*serve), tmp_path / "w.log")
    wait_welcome(ep)
    frames = learn_frames["kitchen"]
    with OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=10, retries=1) as c:
        c.start_sweep("s1", "learn", "kitchen", "A")
        for seq, (h, jpeg) in enumerate(frames):
            c.send_frame("s1", seq, h, None, jpeg, W, H)
        _fill(space, disk)
        with pytest.raises(WorkerBusyError) as busy:
            c.end_sweep("s1", timeout_s=60)
        during = _check(space, db)
        spooled = (tmp_path / "spool" / "s1").exists()
        rc, out = space.run(f"rm '{disk}/fill'")
        assert 0 == rc, out
        final = c.end_sweep("s1", timeout_s=60)
    said, sets = str(busy.value), (final.visit or {}).get("sets")
    assert (True, True) == (f"{db} {FULL}" in said, spooled), said
    assert (("ok", 0), 36, ("ok", 1)) == (during, sets, _check(space, db))


@pytest.mark.parametrize(
    "command",
    [
        ["import", "{dataset}", "--replace"],
        ["prune", "--config", "default+match.threshold=0.5"],
        ["reextract", "--config", "default+extract.n_features=300"],
        ["area", "--area", "open", "kitchen", "office"],
        ["remove", "kitchen/A"],
    ],
    ids=lambda c: c[0],
)
def test_a_db_write_on_a_full_disk_says_so_in_one_line_and_exits_1(
    ns: tuple[MountNamespace, Path], tmp_path: Path, taught_db: Path, command: list[str]
) -> None:
    """`offload db` import, prune, reextract, area and remove on a full disk (a worker
    holding the file open, as in a lab) say the disk holding the file is full, without a
    traceback, exit 1, and leave the database as it was."""
    space, disk = ns
    dataset = tmp_path / "dataset"
    assert 0 == run_offload("db", "export", "--db", taught_db, "--out", dataset).returncode
    db = disk / "db.sqlite"
    rc, out = space.run(f"cp '{taught_db}' '{db}'")
    assert 0 == rc, out
    # a reader holding it open keeps its -shm, as a serving worker does
    hold = "import sqlite3, sys, time; c = sqlite3.connect(sys.argv[1]);"
    hold += "c.execute('SELECT count(*) FROM visits').fetchall(); time.sleep(300)"
    space.spawn("exec " + space.python("-c", hold, str(db)), tmp_path / "hold.log")
    _fill(space, disk)
    args = [a.format(dataset=dataset) for a in command]
    rc, out = space.run(space.python("-m", "offload.cli", "db", *args, "--db", str(db)))
    last = out.strip().splitlines()[-1]
    want = f"offload: error: the disk holding the keypoint database {db} {FULL}"
    assert (1, True, False) == (rc, last.startswith(want), "Traceback" in out), out
    assert 0 == space.run(f"rm '{disk}/fill'")[0]
    assert ("ok", 2) == _check(space, db)


def _frame(sweep: str, seq: int, heading: float, data: bytes) -> list[bytes]:
    f = Frame(
        sweep_id=sweep,
        seq=seq,
        mode="learn",
        place="lab",
        visit="A",
        heading_deg=heading,
        width=W,
        height=H,
        nbytes=len(data),
    )
    return encode(f, data)


def _ask(w: Worker, parts: list[bytes]) -> Any:
    reply = w.handle(parts)
    assert reply is not None  # no learn thread: answered at once
    return decode([reply])[0]


def test_a_learn_the_file_has_no_room_for_keeps_the_real_error_and_is_stored_after(
    tmp_path: Path,
) -> None:
    """Without a mount: the file capped at its size (max_page_count, SQLite's own
    SQLITE_FULL mid-insert, which rolls the transaction back itself) answers busy naming
    the file, not `internal: cannot rollback`; uncapped, the same end stores the visit."""
    frames = render("living_A", [30.0 * i for i in range(6)])
    path = tmp_path / "db.sqlite"
    w = Worker(path)
    try:
        for seq, (h, jpeg) in enumerate(frames):
            assert "stored" == _ask(w, _frame("t", seq, h, jpeg)).kind
        pages = w.db._conn.execute("PRAGMA page_count").fetchone()[0]
        w.db._conn.execute(f"PRAGMA max_page_count = {pages}")
        busy = _ask(w, [pack(End(sweep_id="t", frame_count=6))])
        w.db._conn.execute("PRAGMA max_page_count = 1073741823")
        final = _ask(w, [pack(End(sweep_id="t", frame_count=6))])
    finally:
        w.close()
    with sqlite3.connect(path) as c:
        verdict = c.execute("PRAGMA integrity_check").fetchone()[0]
    assert ("busy", True, "final", 6, "ok") == (
        busy.code,
        f"cannot store the learn of lab/A: the disk holding the keypoint database {path} "
        f"{FULL}" in busy.message,
        final.kind,
        final.visit["sets"],
        verdict,
    ), busy.message
