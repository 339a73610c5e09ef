"""Shared fixtures: one offload worker (CURVE) for the session, its database taught the demo
world's places by learn sweeps through the real Daemon on the sim base."""

from __future__ import annotations

import random
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from robotd.stack import Stack, free_port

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


@pytest.fixture(scope="session")
def taught(tmp_path_factory: pytest.TempPathFactory, world: Any) -> Iterator[tuple[Stack, str]]:
    """A running worker whose database holds visit A of every demo place."""
    from robotd.inprocess import teach_in_process

    stack = Stack(tmp_path_factory.mktemp("stack"))
    endpoint = stack.worker(stack.root / "places.sqlite", free_port())
    try:
        teach_in_process(stack, endpoint, world, visits=("A",), rng=random.Random(7))
        yield stack, endpoint
    finally:
        stack.close()


@pytest.fixture
def stack(tmp_path: Path, taught: tuple[Stack, str]) -> Iterator[Stack]:
    """A per-test stack (its own robotd and emulator) sharing the session's keys dir."""
    s = Stack(tmp_path)
    (tmp_path / "keys").symlink_to(taught[0].root / "keys")
    try:
        yield s
    finally:
        s.close()
