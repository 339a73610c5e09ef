"""Shared fixtures: one offload worker (CURVE) for the session, its database taught the demo
world's places by learn sweeps through the real Daemon on the sim base."""

from __future__ import annotations

import contextlib
import fcntl
import os
import random
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from robotd.stack import Stack, free_port, wait_for

ROOT = Path(__file__).resolve().parents[2]


def robotctl(*args: str, **kw: Any) -> subprocess.CompletedProcess[str]:
    """`python -m robotd.robotctl ARGS` run from the checkout, its output captured as text."""
    return subprocess.run(
        [sys.executable, "-m", "robotd.robotctl", *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        **kw,
    )


@pytest.fixture(scope="session")
def world() -> Any:
    from hal.world.manifest import load_world

    return load_world("demo")


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive flock on `path` (made if need be) while the block runs."""
    with path.open("a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


@pytest.fixture(scope="session")
def taught(tmp_path_factory: pytest.TempPathFactory, world: Any) -> Iterator[tuple[Stack, str]]:
    """A running worker whose database holds visit A of every demo place.

    Taught once per run: the first xdist worker to need it teaches its worker through the
    Daemon and leaves a snapshot of the database in the run's shared temporary folder; the
    others serve a copy of that (a teach is 24 s of CPU, done by each of `make test`'s 3
    processes that needed it)."""
    from robotd.inprocess import teach_in_process

    stack = Stack(tmp_path_factory.mktemp("stack"))
    db = stack.root / "places.sqlite"
    # the folder above each xdist worker's basetemp is this run's; a run without xdist
    # keeps no snapshot (that folder is shared by every run)
    xdist = "PYTEST_XDIST_WORKER" in os.environ
    shared = tmp_path_factory.getbasetemp().parent if xdist else None
    try:
        with contextlib.ExitStack() as held:
            if shared is not None:
                held.enter_context(_locked(shared / "taught.lock"))
            snapshot = None if shared is None else shared / "taught.sqlite"
            if snapshot is not None and snapshot.exists():
                _copy_db(snapshot, db)
                endpoint = stack.worker(db, free_port())
                wait_for(lambda: '"serving"' in stack.log_text("worker"), 60.0, "the worker")
            else:
                endpoint = stack.worker(db, free_port())
                teach_in_process(stack, endpoint, world, visits=("A",), rng=random.Random(7))
                if snapshot is not None:
                    _copy_db(db, snapshot.with_suffix(".part"))
                    snapshot.with_suffix(".part").rename(snapshot)  # whole or not there
        yield stack, endpoint
    finally:
        stack.close()


def _copy_db(src: Path, dst: Path) -> None:
    """A consistent copy of the SQLite file `src` at `dst`, though a worker serves `src`."""
    with (
        contextlib.closing(sqlite3.connect(src)) as s,
        contextlib.closing(sqlite3.connect(dst)) as d,
    ):
        s.backup(d)


@pytest.fixture
def stack(tmp_path: Path, taught: tuple[Stack, str]) -> Iterator[Stack]:
    """A per-test stack (its own robotd and emulator) sharing the session's keys dir."""
    s = Stack(tmp_path)
    (tmp_path / "keys").symlink_to(taught[0].root / "keys")
    try:
        yield s
    finally:
        s.close()
