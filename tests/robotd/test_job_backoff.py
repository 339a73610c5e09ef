"""The wait between a job's tries while its worker is away grows (jobs.retry_after_s, times
jobs.retry_backoff a try, at most jobs.retry_max_s), for real: robotd in-process or as a
process on the sim base, its ZeroMQ link pointed at a port nothing listens at, robotctl as
a process. Before, every wait was retry_after_s."""

from __future__ import annotations

import itertools
import re
import time
from pathlib import Path

import pytest

from robotd.errors import ConfigError
from robotd.inprocess import InProcess
from robotd.settings import JobsSection, load_settings
from robotd.stack import Stack, free_port, request, wait_for
from tests.robotd.conftest import robotctl

pytestmark = pytest.mark.timeout(90)

KITCHEN = "sim://?world=demo&place=kitchen&speed=8&heading=0&seed=3"


def _config(stack: Stack, **jobs: float) -> Path:
    """robotd's TOML on the sim base, its worker endpoint one nothing listens at (a try
    fails within 0.5 s), with the `jobs` settings given."""
    return stack.robotd_config(
        "r",
        KITCHEN,
        "sim://?robot=sim",
        f"tcp://127.0.0.1:{free_port()}",
        insecure=True,
        sweep={"settle_s": 0.0},
        worker={"reply_timeout_s": 0.5, "retries": 0},
        jobs=jobs,
    )


def test_the_default_waits_double_from_10_s_up_to_60_s() -> None:
    """By default the waits after tries 1 to 6 are 10, 20, 40, 60, 60 and 60 s."""
    jobs = JobsSection()
    assert [10.0, 20.0, 40.0, 60.0, 60.0, 60.0] == [jobs.retry_wait_s(a) for a in range(1, 7)]


def test_a_config_from_before_the_backoff_keeps_its_longer_wait() -> None:
    """retry_after_s above 60 s with retry_max_s unset is taken, not refused, and every
    wait is that long (the cap is 60 s or retry_after_s, the longer)."""
    jobs = JobsSection(retry_after_s=120.0)
    assert [120.0, 120.0, 120.0] == [jobs.retry_wait_s(a) for a in range(1, 4)]


def test_a_cap_below_the_first_wait_is_refused_naming_both_keys(tmp_path: Path) -> None:
    """jobs.retry_max_s set below jobs.retry_after_s stops start-up naming both."""
    toml = tmp_path / "robotd.toml"
    toml.write_text("[jobs]\nretry_after_s = 30.0\nretry_max_s = 20.0\n")
    with pytest.raises(ConfigError) as err:
        load_settings(toml)
    assert (
        "jobs: retry_max_s (20) is below retry_after_s (30): it caps the waits that grow "
        "from retry_after_s"
    ) in str(err.value)


def test_robotd_waits_longer_after_each_try_that_finds_no_worker(tmp_path: Path) -> None:
    """A learn whose worker is away is tried 4 times, waiting 0.3, 0.6 and then 1.0 s (the
    cap) between the tries, each try starting no sooner than its wait after the one
    before; then it fails."""
    s = load_settings(
        _config(
            Stack(tmp_path),
            retry_after_s=0.3,
            retry_backoff=2.0,
            retry_max_s=1.0,
            max_attempts=4,
        )
    )
    rp = InProcess(s, KITCHEN)
    try:
        job = rp.store.enqueue("learn", {"place": "kitchen", "visit": "A"})
        for _ in range(4):
            rp.daemon.run_once()  # a try, and the wait after it
        got = rp.store.get(job.id)
        waits = [e["retry_wait_s"] for e in rp.bus.recent(event="job_waiting")]
        starts = [e["time_s"] for e in rp.bus.recent(event="job_started")]
    finally:
        rp.close()
    gaps = [b - a for a, b in itertools.pairwise(starts)]
    assert ([0.3, 0.6, 1.0], "failed", 4) == (waits, got.state, got.attempts), got
    assert [True] * 3 == [gap >= wait for gap, wait in zip(gaps, waits, strict=True)], gaps


def test_status_says_the_backed_off_wait_and_when_the_next_try_is(tmp_path: Path) -> None:
    """After the second failed try `robotctl status` says robotd tries again in the seconds
    left of the doubled wait (JSON retry_wait_s 4 s) and at what local time."""
    stack = Stack(tmp_path)
    cfg = _config(stack, retry_after_s=2.0, retry_backoff=2.0, retry_max_s=4.0, max_attempts=3)
    try:
        sock = stack.robotd(cfg)
        request(sock, {"cmd": "sweep", "place": "kitchen", "visit": "A"})

        def second_wait() -> bool:
            w = request(sock, {"cmd": "status"})["waiting"] or {}
            return w.get("attempt") == 2 and not w.get("checking")

        wait_for(second_wait, 30.0, "the wait after the second try")
        waiting = request(sock, {"cmd": "status"})["waiting"]
        asked_s = time.time()
        r = robotctl("status", "--socket", str(sock))
    finally:
        stack.close()
    said = re.search(
        r"attempt 2 of 3 failed; robotd tries again in ([\d.]+) s, at (\d\d:\d\d:\d\d), "
        r"the frames so far are kept\): offload worker unavailable",
        r.stdout,
    )
    assert said is not None, r.stdout + r.stderr
    told = time.strptime(said.group(2), "%H:%M:%S")
    told_s = told.tm_hour * 3600 + told.tm_min * 60 + told.tm_sec
    due = time.localtime(asked_s + float(said.group(1)))
    due_s = due.tm_hour * 3600 + due.tm_min * 60 + due.tm_sec
    assert (4.0, True, True) == (
        waiting["retry_wait_s"],
        float(said.group(1)) <= 4.0,
        min(abs(told_s - due_s), 86400 - abs(told_s - due_s)) <= 2,  # across midnight too
    ), r.stdout
