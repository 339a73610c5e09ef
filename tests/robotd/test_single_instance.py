"""One robotd per state directory and per control socket: a second one refuses to start,
naming what it found, and leaves the first one's job, socket and robot alone."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import tomli_w

from robotd.control import ControlServer, EventBus
from robotd.errors import ConfigError, RobotdError
from robotd.stack import Stack, free_port, request
from robotd.statelock import StateLock

pytestmark = pytest.mark.timeout(120)


def _config(stack: Stack, name: str, **top: str) -> Path:
    """robotd on the sim base, its worker nobody listens on; `top` overrides top-level keys."""
    cfg = stack.robotd_config(
        name,
        "sim://?speed=4",
        "sim://?robot=sim",
        f"tcp://127.0.0.1:{free_port()}",
        insecure=True,
    )
    import tomllib

    data = {**tomllib.loads(cfg.read_text()), **top}
    cfg.write_text(tomli_w.dumps(data))
    return cfg


def _second(cfg: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "robotd.main", "--config", str(cfg)],
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_a_second_robotd_on_the_state_dir_or_the_socket_refuses_to_start(tmp_path: Path) -> None:
    """A second robotd on the first one's state_dir (another socket) exits 1 naming the
    state_dir and the first one's pid, without touching its queue; one on its socket (another
    state_dir) exits 2 naming the socket; the first is still reachable, its socket there."""
    stack = Stack(tmp_path)
    first = _config(stack, "first")
    try:
        sock = stack.robotd(first)
        pid = stack.procs["robotd"].pid
        job = request(sock, {"cmd": "sweep", "full": True, "frames": 3})["job"]
        state = str(tmp_path / "first-state")
        same_dir = _second(_config(stack, "b", state_dir=state))
        same_sock = _second(_config(stack, "c", control_socket=str(sock)))
        still = request(sock, {"cmd": "job", "id": job["id"]})["job"]
        alive = request(sock, {"cmd": "status"})["ok"]
    finally:
        stack.close()
    assert (1, True, True) == (
        same_dir.returncode,
        f"another robotd (pid {pid}) is running on state_dir {state}" in same_dir.stdout,
        "recovered" not in same_dir.stdout,
    ), same_dir.stdout + same_dir.stderr
    assert (2, True, False) == (
        same_sock.returncode,
        f"another process (another robotd?) is listening on {sock}" in same_sock.stdout,
        "robotd_started" in same_sock.stdout,  # refused before it connected the base
    ), same_sock.stdout + same_sock.stderr
    assert (True, True) == (alive, still["attempts"] <= 1)


def test_the_lock_names_its_holder_and_is_free_once_released(tmp_path: Path) -> None:
    """The lock file holds its holder's pid; a second taker is refused naming it; after
    release the lock can be taken again."""
    first = StateLock(tmp_path)
    first.acquire()
    try:
        with pytest.raises(RobotdError, match=f"pid {os.getpid()}.*state_dir {tmp_path}"):
            StateLock(tmp_path).acquire()
        held = (tmp_path / "robotd.lock").read_text().strip()
    finally:
        first.release()
    with StateLock(tmp_path):
        pass
    assert str(os.getpid()) == held


def test_a_stale_socket_is_replaced_and_a_live_one_left_alone(tmp_path: Path) -> None:
    """A socket file nobody listens on (a crash left it) is replaced; a path another process
    listens on is refused and not unlinked; close() unlinks only the socket it bound."""
    stale = tmp_path / "stale.sock"
    s = socket.socket(socket.AF_UNIX)
    s.bind(str(stale))
    s.close()  # the file stays, nobody listens
    srv = ControlServer(stale, lambda r: {}, EventBus(), group=None)
    srv.start()
    srv.close()
    live = tmp_path / "live.sock"
    other = socket.socket(socket.AF_UNIX)
    other.bind(str(live))
    other.listen(1)
    try:
        with pytest.raises(ConfigError, match="listening on"):
            ControlServer(live, lambda r: {}, EventBus(), group=None).start()
        kept = live.exists()
        # a server whose socket another one replaced leaves the new one alone
        mine = tmp_path / "mine.sock"
        srv2 = ControlServer(mine, lambda r: {}, EventBus(), group=None)
        srv2.start()
        mine.unlink()
        newcomer = socket.socket(socket.AF_UNIX)
        newcomer.bind(str(mine))
        srv2.close()
        newcomer_kept = mine.exists()
        newcomer.close()
    finally:
        other.close()
    assert (False, True, True) == (stale.exists(), kept, newcomer_kept)


def test_a_job_store_another_process_holds_locked_exits_1_to_be_tried_again(
    tmp_path: Path,
) -> None:
    """robotd started on a jobs.sqlite another process holds a write lock on exits 1 (systemd
    starts it again; exit 2 would not) saying it is locked, not that it may be damaged and
    should be moved aside (which would lose the queue)."""
    stack = Stack(tmp_path)
    cfg = _config(stack, "r")
    store = tmp_path / "r-state" / "jobs.sqlite"
    from robotd.jobs import JobStore

    JobStore(store).close()
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sqlite3, sys, time\n"
            f"db = sqlite3.connect({str(store)!r}, isolation_level=None)\n"
            "db.execute('BEGIN IMMEDIATE'); db.execute('UPDATE jobs SET error = error')\n"
            "print('locked', flush=True); time.sleep(60)\n",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and "locked" == holder.stdout.readline().strip()
        run = _second(cfg)
    finally:
        holder.kill()
        holder.wait(5)
    assert (1, True, False) == (
        run.returncode,
        f"the job store {store} is locked by another process (waited 5 s" in run.stdout,
        "move it aside" in run.stdout,
    ), run.stdout + run.stderr
