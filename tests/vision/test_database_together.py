"""Processes that open a new keypoint database at the same moment (two workers of a pool
started together by systemd, on a laptop's one file): every one opens it, the schema
made once. Before, the second to take the write lock ran the first migration again and
exited 2 ("not a usable keypoint database: table meta already exists"), which systemd does
not restart."""

from __future__ import annotations

import contextlib
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

from vision.database import KeypointDB
from vision.schema import SCHEMA_VERSION

ROOT = Path(__file__).resolve().parents[2]
OPEN_AT = """
import sys, time
from vision.database import KeypointDB
time.sleep(max(0.0, float(sys.argv[2]) - time.time()))
KeypointDB(sys.argv[1]).close()
"""


def test_processes_opening_a_new_database_together_all_open_it(tmp_path: Path) -> None:
    for attempt in range(3):
        path = tmp_path / f"new{attempt}.sqlite"
        at = time.time() + 2.0  # after every interpreter has started and imported
        procs = [
            subprocess.Popen(
                [sys.executable, "-c", OPEN_AT, str(path), str(at)],
                cwd=ROOT,
                stderr=subprocess.PIPE,
                text=True,
            )
            for _ in range(4)
        ]
        said = [(p.wait(60), p.stderr.read() if p.stderr else "") for p in procs]
        assert [(0, "")] * 4 == said
        with KeypointDB(path, create=False) as db:
            visits = db.visits()
        with contextlib.closing(sqlite3.connect(path)) as conn:
            version = conn.execute("PRAGMA user_version").fetchone()[0]
        assert (SCHEMA_VERSION, []) == (version, visits)
