"""`offload db reextract` and `prune` while a worker stores learns: the extraction and the
matching run outside any write transaction, each visit written in a short one of its own,
so a learn stored meanwhile succeeds; a visit removed meanwhile is skipped and said; a
killed re-extraction leaves every visit old or new whole, and running it again finishes
it. Each command runs in a process of its own, paused (or killed) at a chosen extraction."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vision.config import preset
from vision.database import KeypointDB

from .conftest import make_pano, sweep_frames, three_visits

# the command, its vision.db_upkeep `extract` (or `keep_masks`) wrapped: "wait" pauses the
# first call until the file argv[2] exists, "kill" SIGKILLs the process at call argv[2]
_RUN = """
import os, signal, sys, time
from pathlib import Path
import vision.db_upkeep as up
mode, arg, name = sys.argv[1], sys.argv[2], sys.argv[3]
real = getattr(up, name)
calls = 0
def wrapped(*a, **k):
    global calls
    calls += 1
    if calls == 1:
        print("started", flush=True)
        while mode == "wait" and not Path(arg).exists():
            time.sleep(0.02)
    if mode == "kill" and calls == int(arg):
        os.kill(os.getpid(), signal.SIGKILL)
    return real(*a, **k)
setattr(up, name, wrapped)
from offload.cli import main
sys.exit(main(sys.argv[4:]))
"""

OTHER = "default+extract.n_features=60"


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return three_visits(tmp_path_factory.mktemp("upkeep") / "k.sqlite")


@pytest.fixture
def path(tmp_path: Path, built: Path) -> Path:
    shutil.copyfile(built, tmp_path / "k.sqlite")
    return tmp_path / "k.sqlite"


def _start(
    path: Path, mode: str, arg: str, *command: str, hook: str = "extract"
) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-c", _RUN, mode, arg, hook, "db", *command, "--db", str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    assert "started" == proc.stdout.readline().strip()
    return proc


def _keypoints(path: Path) -> dict[str, list[bytes]]:
    with KeypointDB(path, create=False) as db:
        rows = db._conn.execute(
            "SELECT p.name || '/' || v.name, s.descriptors FROM sets s JOIN visits v"
            " ON v.id=s.visit_id JOIN places p ON p.id=v.place_id ORDER BY v.id, s.heading_deg"
        ).fetchall()
    out: dict[str, list[bytes]] = {}
    for name, d in rows:
        out.setdefault(name, []).append(d)
    return out


def _n_features(path: Path) -> int:
    """The extraction's n_features the file says it holds."""
    with KeypointDB(path, create=False) as db:
        row = db._conn.execute("SELECT value FROM meta WHERE key='extract_config'").fetchone()
    return int(json.loads(row[0])["n_features"])


def _kept(path: Path, name: str) -> list[int]:
    place, visit = name.split("/")
    with KeypointDB(path, create=False) as db:
        rows = db._conn.execute(
            "SELECT s.n_kept FROM sets s JOIN visits v ON v.id=s.visit_id JOIN places p"
            " ON p.id=v.place_id WHERE p.name=? AND v.name=? ORDER BY s.heading_deg",
            (place, visit),
        ).fetchall()
    return [r[0] for r in rows]


def test_a_learn_stored_while_reextract_runs_succeeds_and_is_reextracted(path: Path) -> None:
    """A learn (another process's KeypointDB, the worker's busy timeout) stored while
    reextract extracts is written at once, and the command re-extracts it too."""
    go = path.parent / "go"
    proc = _start(path, "wait", str(go), "reextract", "--config", OTHER)
    frames = sweep_frames(make_pano(102), (160, 120))
    with KeypointDB(path, create=False) as db:
        t0 = time.monotonic()
        db.add_visit("room2", "A", frames, preset("default"))
        took = time.monotonic() - t0
    go.touch()
    _, err = proc.communicate(timeout=120)
    assert (0, True) == (proc.returncode, took < 2.0), (took, err)
    assert {"room0/A", "room0/B", "room1/A", "room2/A"} == set(_keypoints(path))
    assert all(len(d) <= 60 * 128 for ds in _keypoints(path).values() for d in ds)
    assert 60 == _n_features(path)


def test_a_visit_removed_while_reextract_runs_is_skipped_and_said(path: Path) -> None:
    """A visit removed while reextract extracts it is skipped, named on stderr; the others
    are re-extracted and the command succeeds."""
    go = path.parent / "go"
    proc = _start(path, "wait", str(go), "reextract", "--config", OTHER)
    with KeypointDB(path, create=False) as db:
        db.remove(["room0/A"])
    go.touch()
    _, err = proc.communicate(timeout=120)
    assert 0 == proc.returncode, err
    assert "offload db reextract: visit room0/A was removed meanwhile: skipped" in err
    assert ["room0/B", "room1/A"] == sorted(_keypoints(path))
    assert all(len(d) <= 60 * 128 for ds in _keypoints(path).values() for d in ds)


def test_a_killed_reextract_leaves_visits_whole_and_running_it_again_finishes(
    path: Path,
) -> None:
    """reextract killed in its second visit leaves the first new, the rest old, each whole,
    the file intact and its extraction settings the old ones; run again, all are new."""
    before = _keypoints(path)
    done = shutil.copyfile(path, path.parent / "done.sqlite")
    with KeypointDB(done, create=False) as db:
        db.reextract(preset(OTHER))
    new = _keypoints(done)
    n_first = len(before["room0/A"])
    proc = _start(path, "kill", str(n_first + 3), "reextract", "--config", OTHER)
    proc.communicate(timeout=120)
    assert -signal.SIGKILL == proc.returncode
    after = _keypoints(path)
    whole = {
        name: "new"
        if after[name] == new[name]
        else "old"
        if after[name] == before[name]
        else "mixed"
        for name in before
    }
    assert {"room0/A": "new", "room0/B": "old", "room1/A": "old"} == whole
    with KeypointDB(path, create=False) as db:
        db.check_intact()
    assert 0 == _n_features(path)
    from offload.cli import main

    assert 0 == main(["db", "reextract", "--config", OTHER, "--db", str(path)])
    assert new == _keypoints(path)
    assert 60 == _n_features(path)


def test_a_learn_stored_while_prune_runs_succeeds_and_is_pruned(path: Path) -> None:
    """A learn stored while prune matches is written at once, and pruned by it too."""
    go = path.parent / "go"
    proc = _start(
        path, "wait", str(go), "prune", "--config", "default+match.threshold=0.6", hook="keep_masks"
    )
    frames = sweep_frames(make_pano(102), (160, 120))
    with KeypointDB(path, create=False) as db:
        t0 = time.monotonic()
        db.add_visit("room2", "A", frames, preset("default"))
        took = time.monotonic() - t0
    at_learn = _kept(path, "room2/A")
    go.touch()
    _, err = proc.communicate(timeout=120)
    assert (0, True) == (proc.returncode, took < 2.0), (took, err)
    # pruned at the command's threshold, not the learn's 0.35
    assert at_learn != _kept(path, "room2/A")
