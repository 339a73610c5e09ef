"""A keypoint database of an older schema, as a lab that upgrades and rolls back meets it,
with `offload db` as real processes: the commands that only read leave the file as it
was (an older program, the one rolled back to, still opens it, and a backup is the file as
it was); a command that writes upgrades it and says so once; a file of a newer program is
refused with both ways out, and its way back (an export read by this program) works."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest

from tests.offload.conftest import free_port, kill, run_offload, spawn, wait_log
from tests.vision.conftest import old_schema_copy
from vision.schema import SCHEMA_VERSION

OLD = 3  # the schema of the lab's program before the upgrade (camera fields came in 4)


@pytest.fixture
def old(tmp_path: Path, three_visits_file: Path) -> Path:
    """The three-visit database as a schema-3 program made it, room0 in an area."""
    path = old_schema_copy(three_visits_file, tmp_path / "old.sqlite", OLD)
    with sqlite3.connect(path) as c:
        c.execute("UPDATE places SET area = 'ground floor' WHERE name = 'room0'")
    c.close()
    return path


def _version(path: Path) -> int:
    with sqlite3.connect(path) as c:
        version = int(c.execute("PRAGMA user_version").fetchone()[0])
    c.close()
    return version


@pytest.mark.parametrize(
    "command",
    [
        ["stats", "--json"],
        ["export", "--out", "{tmp}/mine"],
        ["backup", "--out", "{tmp}/copy.sqlite"],
        ["camera", "--json"],
        ["lookalikes", "--json"],
    ],
    ids=lambda c: c[0],
)
def test_a_command_that_only_reads_leaves_an_older_file_as_it_was(
    old: Path, tmp_path: Path, command: list[str]
) -> None:
    """Exit 0, nothing said of an upgrade, the file byte for byte as it was and no -wal or
    -shm left beside it: the older program still opens it."""
    before = old.read_bytes()
    args = [a.replace("{tmp}", str(tmp_path)) for a in command]
    run = run_offload("db", args[0], "--db", old, *args[1:])
    assert (0, "") == (run.returncode, run.stderr)
    assert (True, OLD) == (before == old.read_bytes(), _version(old))
    assert [] == [p.name for p in tmp_path.glob("old.sqlite-*")]


def test_stats_of_an_older_file_reads_it_as_it_is(old: Path, three_visits_file: Path) -> None:
    """Its places, visits and areas, as the current schema's file of the same rows gives,
    the camera fields it lacks read as none stored."""
    got = json.loads(run_offload("db", "stats", "--db", old, "--json").stdout)
    want = json.loads(run_offload("db", "stats", "--db", three_visits_file, "--json").stdout)
    keys = ("places", "visits", "sets", "keypoints", "keypoints_pruned", "place_visits")
    assert [want[k] for k in keys] == [got[k] for k in keys]
    assert {"room0": "ground floor"} == got["areas"]
    camera = json.loads(run_offload("db", "camera", "--db", old, "--json").stdout)
    assert [None] * 3 == [v["stored_hfov_deg"] for v in camera["visits"]]


def test_a_backup_of_an_older_file_is_that_file_as_it_was(old: Path, tmp_path: Path) -> None:
    """The copy a lab takes before an upgrade keeps the schema the program it may roll
    back to reads, and says so."""
    copy = tmp_path / "copy.sqlite"
    run = run_offload("db", "backup", "--db", old, "--out", copy)
    assert (0, OLD, OLD) == (run.returncode, _version(old), _version(copy))
    assert f", schema version {OLD} as the file was (" in run.stdout
    stats = json.loads(run_offload("db", "stats", "--db", copy, "--json").stdout)
    assert {"room0": ["A", "B"], "room1": ["A"]} == stats["place_visits"]


def test_a_command_that_writes_upgrades_an_older_file_saying_so_once(old: Path) -> None:
    """`offload db area` migrates it (a write needs this schema) and says, on stderr, from
    which version to which, that the older program cannot open it now and where the copy
    of it as it was is kept; the next command has nothing to say."""
    first = run_offload("db", "area", "room1", "--area", "upstairs", "--db", old)
    again = run_offload("db", "area", "room1", "--area", "attic", "--db", old)
    assert (0, 0, SCHEMA_VERSION, "") == (
        first.returncode,
        again.returncode,
        _version(old),
        again.stderr,
    )
    assert first.stderr.startswith(
        f"offload: {old}: keypoint database upgraded from schema version {OLD} to "
        f"{SCHEMA_VERSION}; an offload of schema {OLD} cannot open it now."
    )
    assert f" The file as it was is kept in {old}.schema{OLD}.bak (" in first.stderr


def test_a_worker_that_upgrades_an_older_file_logs_it(old: Path, tmp_path: Path) -> None:
    """`offload serve` on a schema-3 file logs db_schema_upgraded, with both versions,
    before it serves."""
    log = tmp_path / "w.log"
    ep = f"tcp://127.0.0.1:{free_port()}"
    proc = spawn(["serve", "--db", str(old), "--bind", ep, "--insecure", "--json-logs"], log)
    try:
        assert wait_log(log, '"serving"', 60), log.read_text()
    finally:
        kill(proc)
    events = [json.loads(x) for x in log.read_text().splitlines() if x.startswith("{")]
    upgraded = [e for e in events if e["event"] == "db_schema_upgraded"]
    assert [(str(old), OLD, SCHEMA_VERSION)] == [
        (e["db"], e["from_version"], e["to_version"]) for e in upgraded
    ]
    assert SCHEMA_VERSION == _version(old)


@pytest.mark.parametrize(
    "command", [["stats"], ["backup", "--out", "{tmp}/c.sqlite"], ["area", "room0", "--none"]]
)
def test_a_newer_programs_file_is_refused_with_both_ways_out(
    three_visits_copy: Path, tmp_path: Path, command: list[str]
) -> None:
    """Exit 2, the file untouched; the message says to upgrade this program or, to roll
    back, to restore the backup or export with the newer program and import with this."""
    newer = three_visits_copy
    with sqlite3.connect(newer) as c:
        c.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    c.close()
    before = newer.read_bytes()
    args = [a.replace("{tmp}", str(tmp_path)) for a in command]
    run = run_offload("db", args[0], "--db", newer, *args[1:])
    assert (2, before) == (run.returncode, newer.read_bytes())
    assert (
        f"offload: error: {newer} has schema version {SCHEMA_VERSION + 1}, newer than this "
        f"program's {SCHEMA_VERSION} (a newer offload upgraded it): upgrade this program, or,"
        " to roll back, restore the backup taken before the upgrade (`offload db backup`), or"
        f" export the file with the newer offload (`offload db export --db {newer} --out"
        " DIR`) and import that with this one (`offload db import DIR --db NEW`)\n"
    ) == run.stderr


def test_an_export_of_an_older_file_imports_into_a_new_one_with_its_places_and_areas(
    old: Path, tmp_path: Path
) -> None:
    """The way back the refusal names, run: `offload db export` then `offload db import`
    into a new file give the same visits and areas (extracted again from the frames)."""
    export = run_offload("db", "export", "--db", old, "--out", tmp_path / "mine")
    new = tmp_path / "new.sqlite"
    imported = run_offload("db", "import", tmp_path / "mine", "--db", new)
    assert (0, 0) == (export.returncode, imported.returncode), export.stderr + imported.stderr
    got = json.loads(run_offload("db", "stats", "--db", new, "--json").stdout)
    assert ({"room0": ["A", "B"], "room1": ["A"]}, {"room0": "ground floor"}) == (
        got["place_visits"],
        got["areas"],
    )
