"""`offload serve --name` and `--max-sweeps`: a worker named by the lab keeps its name in
a pool broker's lines across restarts, a broker says a dead worker's connection is gone
(not "Host unreachable"), and a served worker holds at most --max-sweeps sweeps. Real
`offload serve` processes, a real broker on loopback."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import structlog

from offload.codec import pack, unpack_header
from offload.pool_members import ident_name
from offload.protocol import Hello
from tests.offload.conftest import (
    broker_thread,
    dealer,
    free_port,
    kill,
    members_after,
    request,
    run_offload,
    spawn,
    wait_log,
)
from tests.offload.test_multi_robots import ask, kind, localise

GONE = "worker lab-1's connection is gone (its process exited, or its link dropped)"


def _lost(logs: list[dict[str, Any]], timeout_s: float) -> list[dict[str, Any]]:
    """The captured `worker_lost` lines, once there is one or after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not any(e["event"] == "worker_lost" for e in logs):
        time.sleep(0.05)
    return [e for e in logs if e["event"] == "worker_lost"]


def test_a_named_pool_worker_joins_by_its_name_and_its_death_is_said(
    tmp_path: Path, db_copy: Path
) -> None:
    """`offload serve --connect --name lab-1` joins as lab-1 (not HOST-PID); SIGKILLed, the
    broker drops it saying its connection is gone."""
    with structlog.testing.capture_logs() as logs, broker_thread() as (broker, _, back):
        args = ["serve", "--db", str(db_copy), "--connect", back, "--insecure"]
        proc = spawn([*args, "--name", "lab-1", "--heartbeat-s", "0.2"], tmp_path / "w.log")
        try:
            joined = members_after(broker, 1, 60)
            names = sorted(ident_name(i) for i in broker.members)
        finally:
            kill(proc)
        lost = [(e["worker"], e["why"]) for e in _lost(logs, 10)]
    assert (1, ["lab-1"], [("lab-1", GONE)]) == (joined, names, lost)


def test_a_named_worker_answers_by_its_name(tmp_path: Path, db_copy: Path) -> None:
    """`offload serve --bind --name lab-1`: its welcome says lab-1."""
    ep = f"tcp://127.0.0.1:{free_port()}"
    args = ["serve", "--db", str(db_copy), "--bind", ep, "--insecure", "--json-logs"]
    proc = spawn([*args, "--name", "lab-1"], tmp_path / "w.log")
    try:
        assert wait_log(tmp_path / "w.log", '"serving"', 60), (tmp_path / "w.log").read_text()
        with dealer(ep) as s:
            reply = request(s, [pack(Hello())])
    finally:
        kill(proc)
    assert reply is not None
    assert ("welcome", "lab-1") == tuple(unpack_header(reply[0])[k] for k in ("kind", "worker"))


def test_max_sweeps_bounds_the_sweeps_a_served_worker_holds(
    tmp_path: Path, db_copy: Path, query_frames: list
) -> None:
    """`offload serve --max-sweeps 1`: a second sweep drops the first (logged as
    `sweep_evicted`, a warning: it was live), whose next frame is answered unknown_sweep."""
    ep, log = f"tcp://127.0.0.1:{free_port()}", tmp_path / "w.log"
    args = ["serve", "--db", str(db_copy), "--bind", ep, "--insecure", "--json-logs"]
    proc = spawn([*args, "--max-sweeps", "1"], log)
    try:
        assert wait_log(log, '"serving"', 60), log.read_text()
        with dealer(ep) as s:
            got = [
                kind(ask(s, localise("a", 0, query_frames[0]))),
                kind(ask(s, localise("b", 0, query_frames[0]))),
                kind(ask(s, localise("a", 1, query_frames[1]))),
            ]
    finally:
        kill(proc)
    lines = [json.loads(s) for s in log.read_text().splitlines() if s.startswith("{")]
    evicted = [(e["sweep"], e["level"]) for e in lines if e["event"] == "sweep_evicted"]
    assert (["decision", "decision", "unknown_sweep"], [("a", "warning")]) == (got, evicted)


def test_a_bad_name_or_max_sweeps_is_refused_naming_it(tmp_path: Path) -> None:
    """`--name "lab 1"` and `--max-sweeps 0` are refused (exit 2) before anything starts,
    each saying what it takes."""
    base = ["serve", "--db", tmp_path / "p.sqlite", "--bind", "tcp://127.0.0.1:1", "--insecure"]
    name = run_offload(*base, "--name", "lab 1")
    most = run_offload(*base, "--max-sweeps", "0")
    assert (2, 2) == (name.returncode, most.returncode)
    assert "'lab 1': a worker name is 1 to 64 letters, digits" in name.stderr
    assert "--max-sweeps: '0': must be above 0" in most.stderr
    assert not (tmp_path / "p.sqlite").exists()
