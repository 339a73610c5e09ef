"""`robotctl jobs` and `robotctl job ID` as a user reads them: a job's state said once, a
long error cut short in the table and whole in `job`, and counts in good English."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from robotd.control import ControlServer, EventBus
from robotd.stack import Stack, free_port, request, wait_for
from robotd.status_view import fmt_score, resumed, short_error, status_lines
from robotd.words import counted

pytestmark = pytest.mark.timeout(120)
ROOT = Path(__file__).resolve().parents[2]


def _ctl(sock: Path, *args: str, columns: int = 200) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "robotd.robotctl", *args, "--socket", str(sock)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        env={**os.environ, "COLUMNS": str(columns)},
    )


def _job(job_id: int, state: str, interruptions: int, **kw: Any) -> dict[str, Any]:
    return {
        "id": job_id,
        "kind": "localise",
        "state": state,
        "params": {"full": False},
        "progress": {"frames_sent": 3},
        "result": None,
        "error": None,
        "interruptions": interruptions,
        **kw,
    }


@pytest.fixture
def canned(tmp_path: Path) -> Iterator[Path]:
    """A control socket answering `jobs` and `job` with fixed jobs (robotd's shapes)."""
    jobs = [
        _job(1, "interrupted", 1),
        _job(2, "interrupted", 2),
        _job(3, "failed", 2, error="interrupted by a crash or reboot after 3 frames sent"),
        _job(4, "succeeded", 1),
    ]

    yield from _serving(tmp_path, jobs)


def _serving(tmp_path: Path, jobs: list[dict[str, Any]]) -> Iterator[Path]:
    """A control socket answering `jobs` with `jobs` and `job` with one of them: its path,
    for a fixture to yield from."""

    def answer(req: dict[str, Any]) -> dict[str, Any]:
        if req["cmd"] == "job":
            found = [j for j in jobs if j["id"] == req["id"]]
            if not found:
                raise ValueError(f"no job {req['id']}")
            return {"job": found[0]}
        return {"jobs": jobs}

    srv = ControlServer(tmp_path / "c.sock", answer, EventBus(), group=None)
    srv.start()
    try:
        yield srv.path
    finally:
        srv.close()


def _rows(out: str) -> dict[int, str]:
    rows = {}
    for line in out.splitlines():
        cells = [c.strip() for c in line.split("│")[1:-1]]
        if cells and cells[0].isdigit():
            rows[int(cells[0])] = cells[2]
    return rows


def test_jobs_says_an_interrupted_jobs_state_once(canned: Path) -> None:
    """An interrupted job is `interrupted`, not `interrupted (interrupted)`; one resumed
    before it was cut short again says so; a failed one keeps its count."""
    r = _ctl(canned, "jobs")
    assert {
        1: "interrupted",
        2: "interrupted (resumed)",
        3: "failed (interrupted 2x)",
        4: "succeeded (resumed)",
    } == _rows(r.stdout), r.stdout + r.stderr


def test_job_prints_one_job_whole(canned: Path) -> None:
    """`robotctl job 3`: its state, what it was asked, its frames and its whole error."""
    r = _ctl(canned, "job", "3")
    assert (0, [
        "job 3 localise: failed (interrupted 2x)",
        "frames: 3",
        "error: interrupted by a crash or reboot after 3 frames sent",
    ]) == (r.returncode, r.stdout.splitlines()), r.stderr  # fmt: skip


def test_job_says_a_sweep_stopped_on_its_area_and_an_unknown_place_as_unknown(
    tmp_path: Path,
) -> None:
    """`robotctl job` of a `--stop-on area` localise that stopped sure of the area, not of
    the place: what it was asked says stop on area, its result the area and that the
    place is unknown, its best guess no more (the walk read "kitchen (unknown)")."""
    decision = {"best_place": "kitchen", "status": "unknown", "area": "ground floor"}
    job = _job(8, "succeeded", 0, params={"full": False, "stop_on": "area"})
    job["result"] = {"decision": {**decision, "area_safe": True}, "frames": 4}

    def answer(req: dict[str, Any]) -> dict[str, Any]:
        return {"job": job}

    srv = ControlServer(tmp_path / "c.sock", answer, EventBus(), group=None)
    srv.start()
    try:
        r = _ctl(srv.path, "job", "8")
    finally:
        srv.close()
    assert [
        "job 8 localise: succeeded",
        "what: stop on area",
        "frames: 4",
        "result: unknown (best guess kitchen), area ground floor sure",
    ] == r.stdout.splitlines(), r.stderr


def test_job_of_a_job_robotd_does_not_hold_exits_1(canned: Path) -> None:
    """`robotctl job 99` of an unknown job says robotd's refusal and exits 1."""
    r = _ctl(canned, "job", "99")
    assert (1, "robotctl: no job 99") == (r.returncode, r.stderr.strip())


def _no_worker(stack: Stack) -> Path:
    """robotd over CURVE with nothing at its worker endpoint: a job's try fails in 0.3 s,
    and it waits a minute for the next."""
    return stack.robotd_config(
        "robotd",
        "sim://?speed=8",
        "sim://?robot=sim",
        f"tcp://127.0.0.1:{free_port()}",
        sweep={"settle_s": 0.0},
        worker={"reply_timeout_s": 0.3, "retries": 0},
        jobs={"retry_after_s": 60.0, "max_attempts": 2},
    )


def test_a_worker_aways_reason_is_cut_short_in_jobs_and_whole_in_job(tmp_path: Path) -> None:
    """A job waiting for its worker: at 80 columns its row in `robotctl jobs` is a few
    lines (it was 20, the whole reason wrapped; 5 beside the `when` column), the table
    says where the whole error is, and `robotctl job 1` and `jobs --json` have it whole."""
    stack = Stack(tmp_path)
    try:
        sock = stack.robotd(_no_worker(stack))
        request(sock, {"cmd": "sweep"})
        wait_for(lambda: request(sock, {"cmd": "status"})["state"] == "waiting", 30.0, "a wait")
        table = _ctl(sock, "jobs", columns=80)
        one = _ctl(sock, "job", "1")
        whole = request(sock, {"cmd": "job", "id": 1})["job"]["error"]
    finally:
        stack.close()
    lines = table.stdout.splitlines()
    rows = [line for line in lines if line.startswith("│")]
    assert (True, True, True, f"error: {whole}") == (
        len(rows) <= 5,
        lines[-1] == "(errors cut short: robotctl job ID says a job's whole error)",
        "│ 1  │ localise │ interrupted │" in rows[0],
        one.stdout.splitlines()[-1],
    ), table.stdout


@pytest.mark.parametrize(
    ("error", "short"),
    [
        ("safety stop: e-stop pressed", "safety stop: e-stop pressed"),
        (
            "no worker at tcp://a:5555 (1 try); is it running? If it is ...",
            "no worker at tcp://a:5555 (1 try)",
        ),
        ("is it running? If it is, check", "is it running?"),
        ("a folder (e.g. the keys) was given", "a folder (e.g. the keys) was given"),
        ("first line\nsecond line", "first line"),
        ("word " * 30, ("word " * 16).strip() + "…"),
    ],
)
def test_an_error_is_cut_to_its_first_sentence(error: str, short: str) -> None:
    """The table's error: its first sentence or clause, at most 80 characters."""
    assert short == short_error(error)


def test_counts_are_said_in_good_english() -> None:
    """1 place, 2 places, 0 places."""
    assert ["1 place", "2 places", "0 places"] == [counted(n, "place") for n in (1, 2, 0)]


def test_the_worker_line_says_1_place(tmp_path: Path) -> None:
    """`robotctl worker` of a worker holding one place says `1 place (lab)`."""
    from robotd.robotctl import _worker_line

    line = _worker_line(
        {"endpoint": "tcp://a:5555", "ok": True, "worker": "laptop", "places": ["lab"],
         "max_image_bytes": 4.2e6, "answered_ms": 6.0}
    )  # fmt: skip
    want = "tcp://a:5555: ok, worker laptop, 1 place (lab), images up to 4.2 MB, answered in 6 ms"
    assert want == line


def test_status_says_1_frame_of_a_running_job() -> None:
    """The job line of `robotctl status` after one frame: `(1 frame)`, not `(1 frames)`."""
    reply = {
        "state": "running",
        "uptime_s": 3.0,
        "queued": 0,
        "job": _job(5, "running", 0, progress={"frames_sent": 1}),
        "base": {"url": "sim://"},
        "camera": {"url": "sim://"},
        "worker": {"endpoints": ["tcp://a:5555"], "insecure": False},
    }
    assert "job 5 localise (1 frame)" == status_lines(reply)[1]


def test_a_whole_score_is_shown_without_decimals() -> None:
    """617.0 is `617`; 61.25 keeps its three places."""
    assert ["617", "61.250", "0"] == [fmt_score(x) for x in (617.0, 61.25, 0.0)]


def test_resumed_counts_the_interruptions_before_this_one() -> None:
    """Interrupted a third time: resumed twice before."""
    assert "resumed 2x" == resumed(_job(1, "interrupted", 3))


# --- when a job ran ------------------------------------------------------------------------
def _at(text: str) -> float:
    """`text` (%Y-%m-%d %H:%M:%S) as seconds since the epoch in UTC (the tests' TZ)."""
    import calendar
    import time

    return float(calendar.timegm(time.strptime(text, "%Y-%m-%d %H:%M:%S")))


@pytest.fixture
def timed(tmp_path: Path) -> Iterator[Path]:
    """A control socket answering `jobs` and `job` with jobs that carry their times."""
    created, started, ended = (_at(f"2026-12-25 {t}") for t in ("14:01:00", "14:03:10", "14:05:02"))
    jobs = [
        _job(2, "succeeded", 0, created_s=created, started_s=started, finished_s=ended),
        _job(1, "cancelled", 0, created_s=_at("2026-12-24 09:00:00"), started_s=None,
             finished_s=ended),
    ]  # fmt: skip

    yield from _serving(tmp_path, jobs)


def _utc(sock: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "robotd.robotctl", *args, "--socket", str(sock)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        env={**os.environ, "COLUMNS": "200", "TZ": "UTC"},
    )


def test_jobs_says_when_each_job_was_created_and_ended_in_local_time(timed: Path) -> None:
    """`robotctl jobs` has when each job was created and ended (MM-DD HH:MM; the end's day
    left out where it is the created one's)."""
    out = _utc(timed, "jobs").stdout
    rows = {
        int(cells[0]): cells[3]
        for line in out.splitlines()
        if (cells := [c.strip() for c in line.split("│")[1:-1]]) and cells[0].isdigit()
    }
    assert {2: "12-25 14:01-14:05", 1: "12-24 09:00-12-25 14:05"} == rows, out


def test_job_says_when_it_was_created_and_ran_and_for_how_long(timed: Path) -> None:
    """`robotctl job 2` says when it was created, when it ran and how long it took."""
    r = _utc(timed, "job", "2")
    assert [
        "job 2 localise: succeeded",
        "created: 12-25 14:01",
        "ran: 12-25 14:03 to 14:05 (1 min 52 s)",
        "frames: 3",
    ] == r.stdout.splitlines(), r.stderr


# --- robotctl logs: fewer lines than asked -------------------------------------------------
@pytest.fixture
def busy_bus(tmp_path: Path) -> Iterator[Path]:
    """robotd's control server and event history after a run of frames and decisions (500
    events of every kind kept), its `logs` answered by robotd's own command."""
    from types import SimpleNamespace

    from robotd import commands

    bus = EventBus()
    for i in range(700):
        bus.publish("log", message=f"line {i}") if i % 4 == 0 else bus.publish("frame", seq=i)
    d = SimpleNamespace(bus=bus)  # `logs` reads only robotd's event history
    srv = ControlServer(tmp_path / "c.sock", lambda req: commands.handle(d, req), bus, None)  # type: ignore[arg-type]
    srv.start()
    try:
        yield srv.path
    finally:
        srv.close()


def test_logs_says_on_stderr_why_it_printed_fewer_lines_than_asked(busy_bus: Path) -> None:
    """`robotctl logs --limit 1000` that gets 125 lines says on stderr that robotd keeps
    its last 500 events of every kind, and that the journal has the older lines."""
    r = _ctl(busy_bus, "logs", "--limit", "1000")
    assert (0, 125, True, True) == (
        r.returncode,
        len(r.stdout.splitlines()),
        "125 lines of the 1000 asked: robotd keeps only its last 500 events" in r.stderr,
        "journalctl -u robotd" in r.stderr,
    ), r.stderr


def test_logs_that_got_all_it_asked_says_nothing_more(busy_bus: Path) -> None:
    """`robotctl logs --limit 10` prints 10 lines and nothing on stderr."""
    r = _ctl(busy_bus, "logs", "--limit", "10")
    assert (10, "") == (len(r.stdout.splitlines()), r.stderr), r.stderr
