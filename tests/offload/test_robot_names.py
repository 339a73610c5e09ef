"""The worker's and the broker's lines name each robot by the NAME given to `offload keys
add NAME` (its robots/NAME.key), not by its key's first characters, so a lab with several
robots on one worker can tell whose sweep a line is about. Real workers and a real broker
on loopback with real CURVE keys; the lines captured from structlog."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest
import structlog

from offload import keys
from offload.authorised import AuthorisedKeys, KeyNames
from tests.offload.conftest import robot, secure_pool, thread_worker
from tests.offload.test_multi_robots import ask, end, kind, localise

SWEEP_LINES = ("sweep_open", "decision", "sweep_final")


@pytest.fixture
def key_dir(tmp_path: Path) -> Path:
    """Keys for the worker and two robots, r1 and r2."""
    keys.init_keys(tmp_path / "keys", ("r1", "r2"))
    return tmp_path / "keys"


def _sweep(sock: Any, sweep: str, frames: list[tuple[float, bytes]]) -> str:
    """A localise sweep of `frames` from `sock`; the kind of its end's reply."""
    for seq, shot in enumerate(frames):
        assert "decision" == kind(ask(sock, localise(sweep, seq, shot)))
    return kind(ask(sock, end(sweep, len(frames))))


def _robots(logs: list[dict[str, Any]], events: tuple[str, ...]) -> dict[str, set[str]]:
    """Sweep id -> the `robot` of every captured line of `events` about it."""
    out: dict[str, set[str]] = {}
    for e in logs:
        if e["event"] in events:
            out.setdefault(e["sweep"], set()).add(e["robot"])
    return out


def test_a_workers_sweep_lines_name_each_robot(
    db_copy: Path, key_dir: Path, query_frames: list
) -> None:
    """Two robots' sweeps on one worker: sweep_open, decision and sweep_final each say r1
    or r2, the robot whose sweep it is."""
    with (
        structlog.testing.capture_logs() as logs,
        thread_worker(db_copy, key_dir, insecure=False) as ep,
        robot(ep, key_dir, "r1") as r1,
        robot(ep, key_dir, "r2") as r2,
    ):
        finals = _sweep(r1, "a", query_frames[:2]), _sweep(r2, "b", query_frames[:2])
    counts = {ev: sum(e["event"] == ev for e in logs) for ev in SWEEP_LINES}
    assert (("final", "final"), {"a": {"r1"}, "b": {"r2"}}) == (
        finals,
        _robots(logs, SWEEP_LINES),
    )
    assert {"sweep_open": 2, "decision": 4, "sweep_final": 2} == counts


def test_an_evicted_sweep_names_its_robot(db_copy: Path, key_dir: Path, query_frames: list) -> None:
    """A worker holding one sweep: r2's sweep drops r1's, and `sweep_evicted` names r1."""
    with (
        structlog.testing.capture_logs() as logs,
        thread_worker(db_copy, key_dir, insecure=False, max_sweeps=1) as ep,
        robot(ep, key_dir, "r1") as r1,
        robot(ep, key_dir, "r2") as r2,
    ):
        assert "decision" == kind(ask(r1, localise("a", 0, query_frames[0])))
        assert "decision" == kind(ask(r2, localise("b", 0, query_frames[0])))
    evicted = [
        (e["sweep"], e["robot"], e["finished"]) for e in logs if e["event"] == "sweep_evicted"
    ]
    assert [("a", "r1", False)] == evicted


def test_a_pool_names_each_robot_at_the_broker_and_the_worker(
    db_copy: Path, key_dir: Path, query_frames: list
) -> None:
    """Through a CURVE pool broker: its `sweep_pinned` names r1 and r2, and so do the
    worker's sweep lines (the broker passes the robot's key; the worker names it by its
    own robots/ folder)."""
    with (
        structlog.testing.capture_logs() as logs,
        secure_pool(db_copy, key_dir) as (_, front),
        robot(front, key_dir, "r1") as r1,
        robot(front, key_dir, "r2") as r2,
    ):
        finals = _sweep(r1, "a", query_frames[:2]), _sweep(r2, "b", query_frames[:2])
    want = {"a": {"r1"}, "b": {"r2"}}
    assert (("final", "final"), want, want) == (
        finals,
        _robots(logs, ("sweep_pinned",)),
        _robots(logs, SWEEP_LINES),
    )


def test_a_key_added_while_serving_is_named_and_an_unnamed_one_by_its_prefix(
    key_dir: Path,
) -> None:
    """`offload keys add r3` while serving: the next look names r3's key r3; a key with no
    file is named by its first 8 characters, no key at all (no CURVE) by ""."""
    clock = [0.0]
    authorised = AuthorisedKeys("robots", key_dir / keys.ROBOTS_DIR, clock=lambda: clock[0])
    names = KeyNames(key_dir / keys.ROBOTS_DIR, clock=lambda: clock[0])
    keys.add_robot(key_dir, "r3")
    r3 = keys.load_public(key_dir / "r3.key").decode()
    before = authorised.name_of(r3), names.name_of(r3)
    clock[0] += 2.0  # past CHECK_S: the folder is looked at again
    time.sleep(0.01)
    after = authorised.name_of(r3), names.name_of(r3)
    stranger = "x" * 40
    assert ((r3[:8], "r3"), ("r3", "r3"), (stranger[:8], ""), ("r1", "r1")) == (
        before,
        after,
        (names.name_of(stranger), names.name_of("")),
        (
            authorised.name_of(keys.load_public(key_dir / "r1.key").decode()),
            names.name_of(keys.load_public(key_dir / "r1.key").decode()),
        ),
    )


def test_a_revoked_robot_keeps_its_name(key_dir: Path) -> None:
    """A robot revoked while its sweeps are held is still named r1 in the lines after."""
    clock = [0.0]
    authorised = AuthorisedKeys("robots", key_dir / keys.ROBOTS_DIR, clock=lambda: clock[0])
    r1 = keys.load_public(key_dir / "r1.key").decode()
    keys.revoke_robot(key_dir, "r1")
    clock[0] += 2.0
    assert (False, "r1") == (authorised.allows(r1), authorised.name_of(r1))
