"""`offload`'s exit codes as a script or systemd sees them, real processes: 75 for a
database another process holds locked (try again later), 2 for a command that is wrong
(it fails the same way again), and offload-worker.service restarting a worker whose
database was locked at its start but not one given a bad flag."""

from __future__ import annotations

from pathlib import Path

import pytest

from offload.cli import EXIT_BUSY
from tests.offload.conftest import ROOT, free_port, run_offload
from tests.vision.conftest import old_schema_copy
from tests.vision.test_database_locks import held

UNIT = ROOT / "systemd" / "offload-worker.service"


def _unit_restarts(code: int) -> bool:
    """Whether offload-worker.service (Restart=on-failure) starts the worker again after it
    exits `code`: any code but 0 and those RestartPreventExitStatus names."""
    lines = UNIT.read_text().splitlines()
    assert "Restart=on-failure" in lines
    prevented = {
        int(c)
        for x in lines
        if x.startswith("RestartPreventExitStatus=")
        for c in x.split("=", 1)[1].split()
    }
    return code != 0 and code not in prevented


def test_a_locked_database_exits_75_a_wrong_command_2(three_visits_copy: Path) -> None:
    """Locked by another process: 75 and the message to try again; the same command on
    a free file with a place it lacks: 2."""
    db = three_visits_copy
    with held(db, "BEGIN IMMEDIATE"):
        locked = run_offload("db", "area", "room0", "--area", "open", "--db", db)
    wrong = run_offload("db", "area", "nowhere", "--area", "open", "--db", db)
    assert (EXIT_BUSY, 2) == (locked.returncode, wrong.returncode)
    assert "try again when it is done" in locked.stderr
    assert "no place 'nowhere'" in wrong.stderr


@pytest.mark.parametrize(
    "args",
    [
        ["db", "stats", "--db", "{tmp}/missing.sqlite"],
        ["db", "stats"],  # usage: --db missing
        ["db", "remove", "nowhere", "--db", "{db}"],
    ],
    ids=["missing file", "usage", "unknown name"],
)
def test_a_command_that_is_wrong_exits_2(
    tmp_path: Path, three_visits_copy: Path, args: list[str]
) -> None:
    run = run_offload(
        *[a.replace("{tmp}", str(tmp_path)).replace("{db}", str(three_visits_copy)) for a in args]
    )
    assert (2, True) == (run.returncode, "error:" in run.stderr)


def test_a_command_that_only_reads_is_not_stopped_by_a_writers_lock(
    three_visits_copy: Path,
) -> None:
    """WAL: stats reads while another process holds the write lock (a worker storing a
    learn), exit 0."""
    with held(three_visits_copy, "BEGIN IMMEDIATE"):
        run = run_offload("db", "stats", "--db", three_visits_copy, "--json")
    assert (0, "") == (run.returncode, run.stderr)


def test_a_worker_whose_database_is_locked_at_its_start_exits_75_and_is_restarted(
    tmp_path: Path, three_visits_file: Path
) -> None:
    """`offload serve` on a file it must migrate while another process holds the write
    lock exits 75, which the unit restarts; a bad flag exits 2, which it does not."""
    old = old_schema_copy(three_visits_file, tmp_path / "old.sqlite", 3)
    ep = f"tcp://127.0.0.1:{free_port()}"
    with held(old, "BEGIN IMMEDIATE"):
        locked = run_offload("serve", "--db", old, "--bind", ep, "--insecure")
    bad_flag = run_offload("serve", "--db", old, "--bind", ep, "--insecure", "--bogus")
    assert (EXIT_BUSY, 2) == (locked.returncode, bad_flag.returncode)
    assert f"{old} is locked by another process" in locked.stderr
    assert (True, False) == (_unit_restarts(locked.returncode), _unit_restarts(2))


def test_help_lists_the_exit_codes() -> None:
    """`offload --help` ends with every exit code, 75 the busy one."""
    run = run_offload("--help")
    codes = [x.split()[0] for x in run.stdout.split("exit codes:\n", 1)[1].splitlines()]
    assert ["0", "1", "2", str(EXIT_BUSY), "130", "141"] == [c for c in codes if c.isdigit()]
    assert f"  {EXIT_BUSY}   busy: a keypoint database locked by another process" in run.stdout
