"""docs/robotd.md's "Your own sweeps on the sim", run as it is written (its worker's port
the only change, so that runs in parallel do not meet): two places taught and one
localised; and with the worker's port held by another program, the recipe stops at its
first `at`, saying so, without a sweep waiting minutes for a worker."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import textwrap
import time
from pathlib import Path

import pytest

from robotd.stack import free_port

pytestmark = pytest.mark.timeout(300)
ROOT = Path(__file__).resolve().parents[2]


def recipe(port: int) -> str:
    """The section's shell block, dedented, its worker on `port` instead of 5555."""
    doc = (ROOT / "docs" / "robotd.md").read_text()
    section = doc.split("### Your own sweeps on the sim", 1)[1]
    lines = section.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("    "))
    end = next(i for i in range(start, len(lines)) if not lines[i].startswith("    "))
    return textwrap.dedent("\n".join(lines[start:end])).replace("5555", str(port))


def _run(tmp_path: Path, port: int, timeout_s: float) -> tuple[int, str, float]:
    """The recipe in bash from a folder holding the repository's .venv, as from a checkout:
    its exit code, all it printed and how long it took. Every process it started (one
    process group) is ended after."""
    (tmp_path / ".venv").symlink_to(ROOT / ".venv")
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROBOTD_")}
    env.pop("NOTIFY_SOCKET", None)
    t0 = time.monotonic()
    proc = subprocess.Popen(
        ["bash", "-c", recipe(port)],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        text=True,
        start_new_session=True,  # its robotd and worker with it, ended by its group below
    )
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    finally:
        # bash without job control keeps its background jobs in its own process group
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    return proc.returncode, out, time.monotonic() - t0


def test_the_sim_recipe_teaches_two_places_and_localises_the_kitchen(tmp_path: Path) -> None:
    """The recipe as written: kitchen and office learnt, then the robot put down 0.3 m off
    the kitchen's spot is told kitchen, confident and safe."""
    rc, out, _ = _run(tmp_path, free_port(), 240.0)
    assert (0, True, True, True) == (
        rc,
        "learnt kitchen/" in out,
        "learnt office/" in out,
        "decision: kitchen (confident, safe)" in out,
    ), out[-4000:]


def test_the_sim_recipe_stops_where_its_worker_did_not_start(tmp_path: Path) -> None:
    """The worker's port held by another program: offload serve cannot bind it, and the
    recipe's `at` says robotd reaches no worker, the next ones that the worker is not
    running, and no sweep is asked (one went on for 7 minutes of retries)."""
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        _, out, took_s = _run(tmp_path, held.getsockname()[1], 120.0)
    assert (True, True, 2, False, True) == (
        "Address already in use" in out,
        "stop here: robotd reaches no worker" in out,
        out.count("stop here: offload serve is not running"),
        "job 1" in out,
        took_s < 60,  # its first `at` about 12 s (robotctl worker's 10), the others at once
    ), out[-4000:]
