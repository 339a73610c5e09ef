"""`robotctl jobs --state/--kind/--since` against a real robotd holding a day of history,
their bad values refused by name, and the table piped one line a job."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest

from robotd import jobs as robotd_jobs
from robotd.ctl_args import JOB_KINDS, JOB_STATES, since_s
from robotd.jobs import JobStore
from robotd.stack import Stack, free_port, request

pytestmark = pytest.mark.timeout(120)
ROOT = Path(__file__).resolve().parents[2]
JOBS = 36  # one every 5 minutes: the newest 150 s old, the oldest 2 h 55 min
KINDS = ("localise", "learn", "rotate")
ENDS = ("succeeded", "failed", "cancelled")
PARAMS: dict[str, dict[str, Any]] = {
    "localise": {"full": False},
    "learn": {"place": "office", "visit": "V"},
    "rotate": {"angle_deg": 90.0},
}
LONG_ERROR = (
    "no worker at tcp://laptop-in-the-lab-office:5555 answered within 30 s (3 tries); "
    "is it running? If it is, check its keys"
)


def _ctl(sock: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """robotctl on a pipe (not a terminal), $COLUMNS unset: as from cron or ssh."""
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    return subprocess.run(
        [sys.executable, "-m", "robotd.robotctl", *args, "--socket", str(sock)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        env=env,
    )


def _history(store_path: Path, now_s: float) -> list[dict[str, Any]]:
    """`JOBS` finished jobs, oldest first, each kind and end in turn; returns what each is."""
    made: list[dict[str, Any]] = []
    created = [now_s]
    store = JobStore(store_path, clock=lambda: created[0])
    try:
        for i in range(JOBS):
            kind, end = KINDS[i % 3], ENDS[(i // 3) % 3]
            created[0] = now_s - (JOBS - i) * 300 + 150
            job = store.enqueue(kind, PARAMS[kind])
            if end == "cancelled":
                store.cancel(job.id)
            else:
                claimed = store.claim_next()
                assert claimed is not None and claimed.id == job.id
                store.finish(job.id, end, error=LONG_ERROR if end == "failed" else None)
            made.append({"id": job.id, "kind": kind, "state": end, "created_s": created[0]})
    finally:
        store.close()
    return made


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, list[dict[str, Any]]]]:
    """A real robotd (sim base and camera, no worker) over a job store with `JOBS`
    finished jobs: its socket and the jobs it holds."""
    stack = Stack(tmp_path_factory.mktemp("lab"))
    try:
        cfg = stack.robotd_config(
            "robotd", "sim://?speed=8", "sim://?robot=sim", f"tcp://127.0.0.1:{free_port()}"
        )
        state = stack.root / "robotd-state"
        state.mkdir(parents=True, exist_ok=True)
        made = _history(state / "jobs.sqlite", time.time())
        yield stack.robotd(cfg), made
    finally:
        stack.close()


def _ids(r: subprocess.CompletedProcess[str]) -> list[int]:
    return [j["id"] for j in json.loads(r.stdout)["jobs"]]


def _newest_first(made: list[dict[str, Any]], **want: Any) -> list[int]:
    return [j["id"] for j in reversed(made) if all(j[k] in v for k, v in want.items())]


def test_the_parser_knows_the_states_and_kinds_of_the_job_store() -> None:
    """robotctl's lists of states and kinds are robotd.jobs' (kept apart for start-up)."""
    assert (robotd_jobs.STATES, robotd_jobs.KINDS) == (JOB_STATES, JOB_KINDS)


def test_state_lists_only_the_jobs_in_those_states(
    lab: tuple[Path, list[dict[str, Any]]],
) -> None:
    """`--state failed,cancelled` lists the failed and cancelled jobs only, newest first."""
    sock, made = lab
    r = _ctl(sock, "--json", "jobs", "--limit", "1000", "--state", "failed,cancelled")
    assert (0, _newest_first(made, state=("failed", "cancelled"))) == (r.returncode, _ids(r))


def test_kind_and_since_narrow_the_list_together(lab: tuple[Path, list[dict[str, Any]]]) -> None:
    """`--state failed --kind rotate --since 1h`: the failed turns of the last hour."""
    sock, made = lab
    r = _ctl(sock, "--json", "jobs", "--state", "failed", "--kind", "rotate", "--since", "1h")
    hour_ago = time.time() - 3600
    want = [i for i in _newest_first(made, state=("failed",), kind=("rotate",))]
    want = [i for i in want if made[i - 1]["created_s"] >= hour_ago]
    assert (0, want, True) == (r.returncode, _ids(r), bool(want)), r.stdout


def test_since_an_iso_time_lists_the_jobs_queued_from_then(
    lab: tuple[Path, list[dict[str, Any]]],
) -> None:
    """`--since 2026-12-25T14:00` (local) lists the jobs created at or after it."""
    sock, made = lab
    at = datetime.fromtimestamp(made[20]["created_s"] - 1).isoformat(timespec="seconds")
    r = _ctl(sock, "--json", "jobs", "--limit", "1000", "--since", at)
    assert (0, list(range(JOBS, 20, -1))) == (r.returncode, _ids(r))


def test_the_table_says_when_no_job_matches(lab: tuple[Path, list[dict[str, Any]]]) -> None:
    """A filter that matches nothing says so, naming the filter, and exits 0."""
    sock, _ = lab
    r = _ctl(sock, "jobs", "--state", "running,queued", "--kind", "learn")
    assert (0, "no job matches: state running or queued, kind learn\n") == (r.returncode, r.stdout)


@pytest.mark.parametrize(
    ("args", "said"),
    [
        (
            ("--state", "failed,done"),
            "argument --state: unknown state 'done': expected one or more of queued, running,"
            " interrupted, succeeded, failed, cancelled, comma-separated",
        ),
        (
            ("--kind", "sweep"),
            "argument --kind: unknown kind 'sweep': expected one or more of learn, localise,"
            " rotate, comma-separated",
        ),
        (
            ("--since", "yesterday"),
            "argument --since: 'yesterday' is not a time: expected a duration (2h, 30m, 1h30m,"
            " 45s, 1d), an ISO time (2026-12-25T14:00) or HH:MM today",
        ),
    ],
)
def test_a_bad_filter_is_a_usage_error_naming_it(
    tmp_path: Path, args: tuple[str, ...], said: str
) -> None:
    """A state, kind or time robotctl does not know: exit 2, naming it and what is allowed."""
    r = _ctl(tmp_path / "none.sock", "jobs", *args)
    assert (2, f"robotctl jobs: error: {said}") == (r.returncode, r.stderr.splitlines()[-1])


def test_robotd_refuses_an_unknown_state_naming_it(
    lab: tuple[Path, list[dict[str, Any]]],
) -> None:
    """A `jobs` request with a state robotd does not know is refused naming it."""
    sock, _ = lab
    r = request(sock, {"cmd": "jobs", "states": ["failed", "lost"]})
    assert (
        False,
        "states: unknown 'lost': expected one of queued, running, interrupted, succeeded,"
        " failed, cancelled",
    ) == (r["ok"], r["error"])


def test_since_reads_durations_times_and_hh_mm_today() -> None:
    """`--since`: 1h30m back from now, an ISO time with its zone, 08:15 today (local)."""
    now = datetime(2026, 12, 25, 17, 0).timestamp()
    assert (now - 5400, now - 172800, 1798207200.0, datetime(2026, 12, 25, 8, 15).timestamp()) == (
        since_s("1h30m", now),
        since_s("2d", now),
        since_s("2026-12-25T14:00+00:00", now),
        since_s("08:15", now),
    )


def test_piped_jobs_are_one_line_each(lab: tuple[Path, list[dict[str, Any]]]) -> None:
    """`robotctl jobs --limit 30 | cat`: the table's borders, its header and 30 rows, each
    job on one line holding its id (at 80 columns each row wrapped onto two or more)."""
    sock, _ = lab
    r = _ctl(sock, "jobs", "--limit", "30")
    lines = r.stdout.splitlines()
    table = lines[:-1] if lines[-1].startswith("(errors cut short") else lines
    rows = table[3:-1]  # top border, header, rule; bottom border
    ids = [row.split("│")[1].strip() for row in rows]
    assert (0, 34, [str(i) for i in range(JOBS, JOBS - 30, -1)]) == (
        r.returncode,
        len(table),
        ids,
    ), r.stdout
