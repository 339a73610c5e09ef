"""`offload serve` and `offload db ...` run as real processes on a keypoint database damaged
on disk: each exits 2 (which offload-worker.service does not restart) with one line naming
the file, what SQLite said and what to do, and no traceback; an export of a damaged file
writes nothing, even where its own reads would not meet the damage."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.offload.conftest import free_port, run_offload
from tests.vision.conftest import damage
from vision.database import KeypointDB

WHAT_TO_DO = (
    ": with no worker serving it, restore it from a backup or an export (`offload db "
    "import EXPORT --db NEW`), or move it aside (`offload serve` then starts an empty one)"
)


def refusal(db: Path, said: str = "SQLite: database disk image is malformed") -> str:
    return f"offload: error: the keypoint database {db} is damaged ({said}){WHAT_TO_DO}\n"


@pytest.fixture
def db(three_visits_copy: Path) -> Path:
    return three_visits_copy


# a command and the table whose damage it meets
COMMANDS = {
    "stats": (["db", "stats"], "sets"),
    "camera": (["db", "camera"], "sets"),
    "lookalikes": (["db", "lookalikes"], "sets"),
    "prune": (["db", "prune"], "sets"),
    "area": (["db", "area", "room0", "--area", "open"], "places"),
    "remove": (["db", "remove", "room0/B"], "frames"),
}


@pytest.mark.parametrize("command", COMMANDS)
def test_a_command_meeting_the_damage_exits_2_naming_the_file(db: Path, command: str) -> None:
    args, table = COMMANDS[command]
    damage(db, table)
    run = run_offload(*args, "--db", db)
    assert (2, refusal(db)) == (run.returncode, run.stderr)


def test_a_worker_on_a_damaged_database_exits_2_and_is_not_restarted(db: Path) -> None:
    """At its start, loading the stored sweeps: one line after its log, no traceback."""
    damage(db, "sets")
    ep = f"tcp://127.0.0.1:{free_port()}"
    run = run_offload("serve", "--db", db, "--bind", ep, "--insecure", timeout_s=60)
    assert 2 == run.returncode
    assert refusal(db) == run.stderr.splitlines(keepends=True)[-1]
    assert "Traceback" not in run.stderr + run.stdout


def test_an_export_of_a_damaged_file_is_refused_and_writes_nothing(db: Path) -> None:
    """Damaged sets, which the export's reads do not meet (it reads the visits from an
    index and the frames beside them): the integrity check refuses it, naming the page."""
    page = damage(db, "sets")
    run = run_offload("db", "export", "--db", db, "--out", db.parent / "mine")
    assert 2 == run.returncode
    assert run.stderr.startswith(
        f"offload: error: the keypoint database {db} is damaged (SQLite's integrity check: "
        f"Page {page}: "
    )
    assert run.stderr.endswith(WHAT_TO_DO + "\n") and 1 == len(run.stderr.splitlines())
    assert ["k.sqlite"] == [p.name for p in db.parent.iterdir()]  # no folder, no partial


def test_damage_met_compacting_after_a_removal_exits_2_after_saying_the_removal(
    db: Path,
) -> None:
    """room1/A's last frame damaged: removing room0/B does not read it, the compaction
    (VACUUM reads every row) does; the removal is committed and said, then the damage."""
    damage(db, "frames", last_leaf=True)
    run = run_offload("db", "remove", "room0/B", "--db", db)
    assert (2, refusal(db)) == (run.returncode, run.stderr)
    assert run.stdout.startswith(f"removed 1 visit from {db}: room0/B; 2 visits of 2 places")
    with KeypointDB(db, create=False) as kdb:
        assert [("room0", "A"), ("room1", "A")] == kdb.visits()
