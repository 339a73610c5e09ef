"""`offload serve` as a real process: it starts, answers, and stops cleanly on SIGTERM."""

from __future__ import annotations

import signal
from pathlib import Path

from tests.offload.conftest import free_port, kill, spawn, wait_welcome


def test_serve_stops_cleanly_on_sigterm(db_copy: Path, tmp_path: Path) -> None:
    """SIGTERM makes `offload serve` leave its loop and exit 0."""
    ep = f"tcp://127.0.0.1:{free_port()}"
    proc = spawn(
        ["serve", "--db", str(db_copy), "--bind", ep, "--insecure", "--json-logs"],
        tmp_path / "w.log",
    )
    try:
        wait_welcome(ep)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(10)
    finally:
        kill(proc)
    assert (0, True) == (rc, '"event": "stopped"' in (tmp_path / "w.log").read_text())
