"""`offload db stats|remove|area|export` run as real processes against files that are not
what they should be: another program's SQLite file, a locked, read-only or missing one."""

from __future__ import annotations

import json
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from tests.offload.conftest import run_offload
from tests.vision.test_database_locks import held
from vision.database import KeypointDB

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def db(three_visits_copy: Path) -> Path:
    return three_visits_copy


def test_stats_of_another_programs_sqlite_file_is_refused_and_the_file_left_as_it_was(tmp_path):
    path = tmp_path / "foreign.sqlite"
    with sqlite3.connect(path) as c:
        c.execute("CREATE TABLE jobs (id INTEGER PRIMARY KEY)")
    c.close()
    before = path.read_bytes()
    run = run_offload("db", "stats", "--db", path)
    assert 2 == run.returncode
    assert f"offload: error: {path} is not a keypoint database (it holds tables jobs)" in run.stderr
    assert before == path.read_bytes()
    assert ["foreign.sqlite"] == [p.name for p in tmp_path.iterdir()]


def test_stats_lists_every_place_with_its_visits(db):
    """What `offload db remove` takes, in text and JSON."""
    text = run_offload("db", "stats", "--db", db).stdout
    assert "place room0" in text and "A, B" in text and "place room1" in text
    stats = json.loads(run_offload("db", "stats", "--db", db, "--json").stdout)
    assert {"room0": ["A", "B"], "room1": ["A"]} == stats["place_visits"]


def test_stats_says_what_the_next_start_does_with_the_search_graph_file(db):
    """The graph file beside the database: none (the next start builds it), then its size
    and header and that the next start reads it, in text and JSON; the database's own bytes
    do not count it."""
    from vision.config import preset
    from vision.hnsw_file import graph_path
    from vision.session import Localiser

    before = json.loads(run_offload("db", "stats", "--db", db, "--json").stdout)
    with KeypointDB(db) as kdb:
        rows = int(Localiser(kdb, preset("default"), graph_path(db)).model.desc.shape[0])
    after = json.loads(run_offload("db", "stats", "--db", db, "--json").stdout)
    text = run_offload("db", "stats", "--db", db).stdout
    size = graph_path(db).stat().st_size
    assert ("built", None) == (before["graph_file"]["next_start"], before["graph_file"]["bytes"])
    assert {
        "path": str(graph_path(db)),
        "bytes": size,
        "graph_degree": 16,
        "visits": 3,
        "rows": rows,
        "next_start": "loaded",
        "why": "it holds the database's 3 visits",
    } == after["graph_file"]
    assert before["bytes"] == after["bytes"]
    assert [
        f"search graph file: {graph_path(db)}, {size / 1e6:.1f} MB, graph degree 16, 3 visits, "
        f"{rows:,} rows",
        "next start (offload serve --config default): loaded, reads the graph from the file (it"
        " holds the database's 3 visits)",
    ] == text.splitlines()[-3:-1]  # the file's schema last


def test_a_prune_says_the_next_start_builds_the_search_graph_anew(db):
    """Pruned at another threshold, the visits keep other rows than the graph file holds:
    prune's report says the next start rebuilds it, and why."""
    from vision.config import preset
    from vision.hnsw_file import graph_path
    from vision.session import Localiser

    with KeypointDB(db) as kdb:
        Localiser(kdb, preset("default"), graph_path(db))
    spec = "default+match.threshold=0.2"
    got = json.loads(run_offload("db", "prune", "--db", db, "--config", spec, "--json").stdout)
    assert "rebuilt" == got["graph_file"]["next_start"]
    assert got["graph_file"]["why"].startswith("visits with other keypoints now")
    text = run_offload("db", "prune", "--db", db, "--config", spec).stdout
    assert text.splitlines()[-1].startswith(f"next start (offload serve --config {spec}): rebuilt")


def test_remove_of_a_name_not_stored_points_to_stats_of_that_file(db):
    run = run_offload("db", "remove", "hall", "--db", db)
    assert 2 == run.returncode
    assert f"`offload db stats --db {db}` lists them" in run.stderr


def test_a_path_in_a_missing_folder_says_the_folder_is_missing(tmp_path):
    run = run_offload("db", "stats", "--db", tmp_path / "nodir" / "x.sqlite")
    assert 2 == run.returncode
    assert f"no keypoint database at {tmp_path}/nodir/x.sqlite: there is no folder" in run.stderr


def test_a_directory_says_it_is_one(tmp_path):
    run = run_offload("db", "stats", "--db", tmp_path)
    assert 2 == run.returncode
    assert f"{tmp_path} is a directory, not a keypoint database file" in run.stderr


@pytest.mark.parametrize(
    "command", [["area", "room0", "--area", "open"], ["remove", "room0/B"]], ids=lambda c: c[0]
)
def test_a_locked_database_is_refused_naming_it(db, command):
    """Exit 75 (busy: try again later), not 2 (the command is wrong)."""
    with held(db, "BEGIN IMMEDIATE"):
        run = run_offload("db", *command, "--db", db)
    assert 75 == run.returncode
    assert f"offload: error: {db} is locked by another process" in run.stderr
    assert "Traceback" not in run.stderr


def test_remove_while_another_process_reads_says_the_file_was_not_compacted(db):
    with held(db, "BEGIN", "SELECT count(*) FROM sets"):
        run = run_offload("db", "remove", "room0/B", "--db", db)
    assert 0 == run.returncode  # the removal stands
    last = run.stdout.strip().splitlines()[-1]
    assert last.startswith(f"{db}: not compacted") and "another process has it open" in last
    with KeypointDB(db, create=False) as kdb:
        assert [("room0", "A"), ("room1", "A")] == kdb.visits()


def test_export_of_a_database_without_visits_says_so_and_writes_nothing(tmp_path):
    KeypointDB(tmp_path / "empty.sqlite").close()
    run = run_offload("db", "export", "--db", tmp_path / "empty.sqlite", "--out", tmp_path / "mine")
    assert 2 == run.returncode
    assert "empty.sqlite holds no visits to export" in run.stderr
    assert ["empty.sqlite"] == [p.name for p in tmp_path.iterdir()]


def _read_only(folder: Path, *args: object) -> subprocess.CompletedProcess[str]:
    """`offload ARGS` with `folder` mounted read-only (a private mount namespace)."""
    cmd = " ".join(f"'{a}'" for a in (sys.executable, "-m", "offload.cli", *args))
    script = f"mount --bind '{folder}' '{folder}' && mount -o remount,bind,ro '{folder}' && {cmd}"
    return subprocess.run(
        ["unshare", "-rm", "sh", "-c", script],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )


def _can_mount_read_only(tmp_path: Path) -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(
        ["unshare", "-rm", "sh", "-c", f"mount --bind '{tmp_path}' '{tmp_path}'"],
        capture_output=True,
        timeout=30,
    )
    return probe.returncode == 0


def test_a_database_on_a_read_only_mount_is_read_and_refuses_writes(tmp_path, three_visits_file):
    """stats and export read it; a write is refused as read-only, nothing written there."""
    if not _can_mount_read_only(tmp_path):
        pytest.skip("no private read-only mount here (unshare -rm)")
    ro = tmp_path / "ro"
    ro.mkdir()
    shutil.copyfile(three_visits_file, ro / "k.sqlite")
    stats = _read_only(ro, "db", "stats", "--db", ro / "k.sqlite", "--json")
    assert 0 == stats.returncode, stats.stderr
    assert {"room0": ["A", "B"], "room1": ["A"]} == json.loads(stats.stdout)["place_visits"]
    export = _read_only(ro, "db", "export", "--db", ro / "k.sqlite", "--out", tmp_path / "mine")
    assert 0 == export.returncode, export.stderr
    assert ["dataset.json", "room0", "room1"] == sorted(
        p.name for p in (tmp_path / "mine").iterdir()
    )
    area = _read_only(ro, "db", "area", "room0", "--area", "open", "--db", ro / "k.sqlite")
    assert 2 == area.returncode
    assert f"{ro / 'k.sqlite'} is read-only here" in area.stderr
    assert ["k.sqlite"] == [p.name for p in ro.iterdir()]


def test_an_export_into_a_read_only_folder_is_refused_naming_out(tmp_path, three_visits_file):
    """--out in a folder that cannot be written exits 2 naming --out and the folder, not
    an OSError naming the hidden folder the export would have been written in."""
    if not _can_mount_read_only(tmp_path):
        pytest.skip("no private read-only mount here (unshare -rm)")
    ro = tmp_path / "ro"
    ro.mkdir()
    export = _read_only(ro, "db", "export", "--db", three_visits_file, "--out", ro / "mine")
    said = f"offload: error: --out {ro / 'mine'}: cannot write into {ro} (Read-only file system)"
    assert (2, said, []) == (export.returncode, export.stderr.strip(), list(ro.iterdir()))


_CRASH = """
import os, sqlite3, sys
c = sqlite3.connect(sys.argv[1], isolation_level=None)
c.execute("PRAGMA wal_autocheckpoint=0")
c.execute("UPDATE places SET area='open'")
os._exit(0)  # no close: the write stays in the -wal
"""


def test_a_read_only_mount_reads_a_log_left_behind_or_says_what_it_lacks(
    tmp_path, three_visits_file
):
    """A process that died left its write in the -wal: read where the -shm is there too,
    refused naming both where it is not (reading the log needs it)."""
    if not _can_mount_read_only(tmp_path):
        pytest.skip("no private read-only mount here (unshare -rm)")
    ro = tmp_path / "ro"
    ro.mkdir()
    shutil.copyfile(three_visits_file, ro / "k.sqlite")
    subprocess.run([sys.executable, "-c", _CRASH, str(ro / "k.sqlite")], check=True, timeout=60)
    assert (ro / "k.sqlite-wal").stat().st_size > 0
    stats = _read_only(ro, "db", "stats", "--db", ro / "k.sqlite", "--json")
    assert 0 == stats.returncode, stats.stderr
    assert {"room0": "open", "room1": "open"} == json.loads(stats.stdout)["areas"]
    (ro / "k.sqlite-shm").unlink()
    run = _read_only(ro, "db", "stats", "--db", ro / "k.sqlite")
    assert 2 == run.returncode
    assert "read-only here and cannot be read: its write-ahead log k.sqlite-wal" in run.stderr
