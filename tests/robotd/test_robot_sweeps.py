"""`python -m bench.robot_sweeps`: robotd turns real sweeps on the sim base against a real
worker, taught and untaught, and writes what it measured."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(240)


def test_sweeps_the_robot_turns_are_benched_and_written(tmp_path: Path) -> None:
    """Two places taught from visit A, the robot put down at their B spots coarse first:
    both named with confidence (measured: after 5 frames, 120 deg turned, heading 1.5-2.4 deg
    off where it stopped), the untaught sweeps counted, and the JSON's summary is its
    sweeps'."""
    out = tmp_path / "rs.json"
    cmd = [sys.executable, "-m", "bench.robot_sweeps", "--places", "kitchen,office"]
    done = subprocess.run(
        [*cmd, "--spots", "B", "--orders", "30", "--no-full", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=200,
        check=False,
    )
    assert 0 == done.returncode, done.stderr[-2000:]
    result = json.loads(out.read_text())
    [run] = result["runs"]
    taught = [s for s in result["sweeps"] if s["heading_error_deg"] is not None]
    assert (30.0, 2, 2, 0) == (
        run["coarse_deg"],
        run["taught"]["queries"],
        run["taught"]["confident_right"],
        run["taught"]["confident_wrong"],
    )
    # early decisions see a narrow view: the bench measured up to 14 deg off (docs/bench.md)
    assert 2 == len(taught) and all(abs(s["heading_error_deg"]) < 15.0 for s in taught)
    assert 2 == run["untaught"]["queries"]
    assert run["untaught"]["confident_wrong"] == sum(s["confident"] for s in result["sweeps"][2:])
    assert "robot-turned sweeps" in done.stdout


def test_a_spot_the_world_lacks_is_refused_by_name(tmp_path: Path) -> None:
    """`--spots A` (the taught spot) or a spot no place has is refused before anything runs."""
    cmd = [sys.executable, "-m", "bench.robot_sweeps", "--spots", "A,Z"]
    done = subprocess.run(
        [*cmd, "--json", str(tmp_path / "x.json")],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert (1, "spot A, Z: put-downs are at B or C") == (
        done.returncode,
        done.stderr.strip().splitlines()[-1].split(" (")[0],
    )


def test_a_worker_that_died_is_told_with_the_end_of_its_log(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A worker that cannot open its database exits at start; robotd only says no worker
    answered, so the bench prints the end of the worker's log (gone with its temporary
    folder once the run fails)."""
    from bench.robot_sweeps import _tell_exited
    from robotd.stack import Stack, free_port, wait_for

    db = tmp_path / "places.sqlite"
    db.write_bytes(b"not a database at all")
    stack = Stack(tmp_path / "stack")
    try:
        stack.worker(db, free_port())
        proc = stack.procs["worker"]
        wait_for(lambda: proc.poll() is not None, 30.0, "the worker to exit")
        _tell_exited(stack)
    finally:
        stack.close()
    out = capsys.readouterr().out
    assert f"worker exited with {proc.returncode}" in out
    assert "is not a keypoint database (not an SQLite file)" in out
