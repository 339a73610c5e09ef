"""`offload db reextract` and `prune` stopped midway (Ctrl-C, killed) and run again: the
re-run skips the visits the stopped run wrote, says how many it skipped and how many are
left, and ends with the file a run in one go makes. Each command is a real process of the
CLI on a real file, stopped once the file shows some visits written."""

from __future__ import annotations

import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from contextlib import closing
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.offload.conftest import HEADING_TOLERANCE_DEG
from tests.vision.conftest import make_pano, sweep_frames
from vision.database import KeypointDB

ROOT = Path(__file__).resolve().parents[2]
N_VISITS = 10
OTHER = "default+extract.n_features=60"  # fewer keypoints than the stored visits hold
PRUNE = "default+match.threshold=0.2"  # other flags than the stored ones
# per visit, what each command changes: its sets' keypoint (or kept keypoint) counts
CHANGED = {
    "reextract": "SELECT visit_id, group_concat(n_keypoints) FROM sets GROUP BY visit_id",
    "prune": "SELECT visit_id, group_concat(n_kept) FROM sets GROUP BY visit_id",
}
# what a run writes, compared between a stopped and resumed run and a run in one go
CONTENT = (
    "SELECT visit_id, heading_deg, n_keypoints, n_kept, keypoints, descriptors, keep"
    " FROM sets ORDER BY id",
    "SELECT visit_id, hfov_deg, method FROM measured_headings ORDER BY visit_id, hfov_deg",
    "SELECT id, created_at, camera_hfov_deg, camera_closed FROM visits ORDER BY id",
    "SELECT key, value FROM meta ORDER BY key",
)
# two runs' measured headings differ by float noise (~1e-8 deg; tests/offload/conftest.py)
HEADINGS = "SELECT headings FROM measured_headings ORDER BY visit_id, hfov_deg, method"


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A file of N_VISITS visits, one place each (small frames: quick)."""
    path = tmp_path_factory.mktemp("resume") / "k.sqlite"
    with KeypointDB(path) as db:
        for i in range(N_VISITS):
            db.add_visit(f"room{i}", "A", sweep_frames(make_pano(200 + i), (160, 120)))
    return path


@pytest.fixture
def path(tmp_path: Path, built: Path) -> Path:
    return Path(shutil.copyfile(built, tmp_path / "k.sqlite"))


def _rows(path: Path, sql: str) -> list[tuple[Any, ...]]:
    with closing(sqlite3.connect(path)) as c:
        return c.execute(sql).fetchall()


def _same_content(a: Path, b: Path) -> bool:
    """Whether files `a` and `b` hold what a run writes alike, headings within noise."""
    ha, hb = ([np.frombuffer(r[0]) for r in _rows(p, HEADINGS)] for p in (a, b))
    close = len(ha) == len(hb) and all(
        x.shape == y.shape and np.allclose(x, y, rtol=0, atol=HEADING_TOLERANCE_DEG)
        for x, y in zip(ha, hb, strict=True)
    )
    return close and [_rows(a, sql) for sql in CONTENT] == [_rows(b, sql) for sql in CONTENT]


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "offload.cli", "db", *args]


def _one_go(path: Path, command: str, config: str) -> Path:
    """A copy of `path` the command ran on in one go."""
    done = Path(shutil.copyfile(path, path.parent / f"one-go-{command}.sqlite"))
    assert "" == _rerun(done, command, config)
    return done


def _stopped(path: Path, command: str, config: str, sig: signal.Signals) -> int:
    """Run the command on `path`, send it `sig` once the file shows 2 visits written, and
    return how many it wrote."""
    before = dict(_rows(path, CHANGED[command]))
    proc = subprocess.Popen(
        _cli(command, "--config", config, "--db", str(path)),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )

    def written() -> int:
        now = dict(_rows(path, CHANGED[command]))
        return sum(now[k] != v for k, v in before.items())

    deadline = time.monotonic() + 120
    while written() < 2 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    expected = 130 if sig == signal.SIGINT else -sig  # the CLI's Ctrl-C exit code
    assert expected == proc.returncode, err
    return written()


def _touched(path: Path) -> Path:
    """Log (a trigger in the file) the visit of every set row a later command updates."""
    with closing(sqlite3.connect(path)) as c:
        c.executescript(
            "CREATE TABLE touched (visit_id INTEGER);"
            " CREATE TRIGGER log AFTER UPDATE ON sets"
            " BEGIN INSERT INTO touched VALUES (new.visit_id); END;"
        )
    return path


def _visits_touched(path: Path) -> set[int]:
    return {r[0] for r in _rows(path, "SELECT visit_id FROM touched")}


def _rerun(path: Path, command: str, config: str) -> str:
    run = subprocess.run(
        _cli(command, "--config", config, "--db", str(path)),
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert 0 == run.returncode, run.stderr
    return run.stderr


def test_a_reextract_stopped_by_ctrl_c_resumes_with_the_visits_left(path: Path) -> None:
    """A reextract stopped by SIGINT after some visits, run again, re-extracts only the
    visits left, says how many it skipped, and ends as a run in one go."""
    one_go = _one_go(path, "reextract", OTHER)
    done = _stopped(path, "reextract", OTHER, signal.SIGINT)
    assert 0 < done < N_VISITS
    before = dict(_rows(path, CHANGED["reextract"]))
    err = _rerun(_touched(path), "reextract", OTHER)
    said = (
        "offload db reextract: resuming the run stopped before (same settings):"
        f" {done} of {N_VISITS} visits re-extracted by it, skipped; {N_VISITS - done} left\n"
    )
    assert said == err
    new = dict(_rows(one_go, CHANGED["reextract"]))
    left = {v for v, n in before.items() if n != new[v]}
    assert (N_VISITS - done, left) == (len(left), _visits_touched(path))
    assert _same_content(one_go, path)


def test_a_killed_prune_resumes_with_the_visits_left(path: Path) -> None:
    """A prune killed (SIGKILL) after some visits, run again, prunes only the visits left,
    says how many it skipped, and ends as a run in one go."""
    one_go = _one_go(path, "prune", PRUNE)
    done = _stopped(path, "prune", PRUNE, signal.SIGKILL)
    assert 0 < done < N_VISITS
    err = _rerun(_touched(path), "prune", PRUNE)
    said = (
        "offload db prune: resuming the run stopped before (same settings):"
        f" {done} of {N_VISITS} visits pruned by it, skipped; {N_VISITS - done} left\n"
    )
    assert said == err
    assert N_VISITS - done == len(_visits_touched(path))
    assert _same_content(one_go, path)


def test_a_reextract_run_again_with_other_settings_redoes_every_visit(path: Path) -> None:
    """A reextract stopped midway, run again with other settings, re-extracts every visit
    with those, saying so, and ends as a run in one go with them."""
    third = "default+extract.n_features=40"
    one_go = _one_go(path, "reextract", third)
    done = _stopped(path, "reextract", OTHER, signal.SIGINT)
    err = _rerun(_touched(path), "reextract", third)
    said = (
        f"offload db reextract: the run stopped before had other settings ({done} visits"
        f" re-extracted with them): all {N_VISITS} are re-extracted with these\n"
    )
    assert said == err
    assert N_VISITS == len(_visits_touched(path))
    assert _same_content(one_go, path)


def test_a_visit_learned_again_after_the_stop_is_reextracted(path: Path) -> None:
    """A visit the stopped reextract wrote, then learned again (the old settings, the
    file's), is re-extracted by the re-run: the skip holds for the visit as it was."""
    done = _stopped(path, "reextract", OTHER, signal.SIGKILL)
    first = _rows(
        path, "SELECT p.name FROM visits v JOIN places p ON p.id=v.place_id ORDER BY v.id"
    )
    with KeypointDB(path, create=False) as db:
        frames = sweep_frames(make_pano(200), (160, 120))
        db.add_visit(str(first[0][0]), "A", frames, replace=True)
    err = _rerun(path, "reextract", OTHER)
    assert f" {done - 1} of {N_VISITS} visits re-extracted by it, skipped;" in err
    assert all(int(n) <= 60 for (n,) in _rows(path, "SELECT n_keypoints FROM sets"))


def test_a_visit_another_writer_changed_after_the_stop_is_pruned_again(path: Path) -> None:
    """A visit the stopped prune wrote, its flags then written by a program that knows no
    marks (an older offload's prune, here its UPDATE), is pruned again by the re-run."""
    one_go = _one_go(path, "prune", PRUNE)
    done = _stopped(path, "prune", PRUNE, signal.SIGKILL)
    with closing(sqlite3.connect(path)) as c, c:
        c.execute("UPDATE sets SET n_kept=n_kept-1 WHERE visit_id=(SELECT min(id) FROM visits)")
    err = _rerun(path, "prune", PRUNE)
    assert f" {done - 1} of {N_VISITS} visits pruned by it, skipped;" in err
    assert _same_content(one_go, path)
