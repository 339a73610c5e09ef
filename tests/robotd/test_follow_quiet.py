"""A followed sweep whose worker goes quiet (SIGSTOP): `robotctl sweep` says what status
says within seconds, and when the worker answers again, rather than nothing until the
link's tries run out; a sweep resumed after its worker was away goes on counting from
where it was; status names no `None` for a decision that matched nothing yet."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from rich.console import Console
from rich.progress import Progress

from robotd.live_line import LiveLine, said
from robotd.stack import Stack, free_port, wait_for
from robotd.status_view import decision_line
from tests.robotd.conftest import ROOT, robotctl
from tests.robotd.test_robotctl import _in_the_office

pytestmark = pytest.mark.timeout(150)


class _Lines:
    """A robotctl run's stdout, a line at a time as it comes, each with its arrival time."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "robotd.robotctl", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=ROOT,
        )
        self.lines: list[tuple[float, str]] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append((time.monotonic(), line.rstrip("\n")))

    def first(self, text: str) -> float | None:
        """When the first line holding `text` came (None: none yet)."""
        return next((t for t, line in list(self.lines) if text in line), None)

    def wait(self, timeout_s: float) -> int:
        rc = self.proc.wait(timeout_s)
        self._reader.join(5.0)
        return rc

    @property
    def text(self) -> str:
        return "\n".join(line for _, line in self.lines)


def test_piped_sweep_says_the_worker_is_quiet_and_answers_again(tmp_path: Path) -> None:
    """A learn piped to a file, its worker SIGSTOPped after two frames and continued within
    its link tries: a line says NO ANSWER within 4 s of the stop, one says it answers again
    after the continue, and the learn succeeds (exit 0)."""
    stack, port = Stack(tmp_path), free_port()
    cfg = _in_the_office(stack, port, settle_s=0.2, worker={"reply_timeout_s": 3.0, "retries": 3})
    try:
        stack.worker(stack.root / "empty.sqlite", port, insecure=True)
        sock = stack.robotd(cfg)
        run = _Lines("sweep", "--learn", "office", "--frames", "12", "--socket", str(sock))
        wait_for(lambda: run.first(" 2/12 ") is not None, 60.0, "two frames", 0.02)
        worker = stack.procs["worker"]
        worker.send_signal(signal.SIGSTOP)
        stopped = time.monotonic()
        try:
            wait_for(lambda: run.first("NO ANSWER") is not None, 10.0, "the NO ANSWER line")
        finally:
            worker.send_signal(signal.SIGCONT)
        continued = time.monotonic()
        rc = run.wait(60.0)
    finally:
        stack.close()
    quiet, again = run.first("NO ANSWER"), run.first("the worker answers again")
    assert (0, True, True, True) == (
        rc,
        quiet is not None and quiet - stopped < 4.0,
        re.search(
            rf"^job 1: NO ANSWER from tcp://127\.0\.0\.1:{port} for \d+ s \(\d+ requests? "
            r"unanswered, sent or queued to send; link try 1 of 4, then the job waits for the "
            r"worker\)$",
            run.text,
            re.M,
        )
        is not None,
        again is not None and again >= continued,
    ), run.text


def test_resumed_sweep_goes_on_counting_and_names_the_job_attempt(tmp_path: Path) -> None:
    """A localise piped to a file whose worker stays stopped until the job's first attempt
    fails: the waiting line names the job's attempt, the worker's answering again is said,
    and the frame counts go on rising (no 1/12 ... again from the replayed decisions)."""
    stack, port = Stack(tmp_path), free_port()
    cfg = _in_the_office(
        stack,
        port,
        settle_s=0.1,
        worker={"reply_timeout_s": 1.0, "retries": 1},
        jobs={"retry_after_s": 1.0},
    )
    try:
        stack.worker(stack.root / "places.sqlite", port, insecure=True)
        sock = stack.robotd(cfg)
        learn = robotctl("sweep", "--learn", "office", "--frames", "12", "--socket", str(sock))
        assert 0 == learn.returncode, learn.stdout + learn.stderr
        run = _Lines("sweep", "--full", "--frames", "12", "--socket", str(sock))
        wait_for(lambda: run.first(" 3/12 ") is not None, 60.0, "three decisions", 0.02)
        worker = stack.procs["worker"]
        worker.send_signal(signal.SIGSTOP)
        try:
            wait_for(lambda: run.first("waiting for the offload worker") is not None, 30.0, "wait")
        finally:
            worker.send_signal(signal.SIGCONT)
        rc = run.wait(60.0)
    finally:
        stack.close()
    counts = [int(n) for n in re.findall(r"^job 2 localise +(\d+)/12 ", run.text, re.M)]
    assert (6, True, True, True) == (
        rc,
        counts == sorted(set(counts)) and counts[-1] == 12,
        "job 2 waiting for the offload worker (attempt 1 of 5 failed; " in run.text,
        "job 2: the worker answers again" in run.text,
    ), run.text


def test_status_names_no_none_before_a_place_matches() -> None:
    """Status's last decision of a frame that matched nothing (best_place null, as the
    worker sends it) says no place matched yet, not `best guess None`."""
    d = {"frame_count": 1, "best_place": None, "ratio": None, "status": "not_yet", "job_id": 12}
    assert (
        "last decision: not_yet (no place matched yet), ratio -, after 1 frame (job 12, running)"
        == (decision_line(d, running=True))
    )


def test_live_line_keeps_the_silence_whole_at_80_columns() -> None:
    """On an 80-column terminal a worker's silence keeps `NO ANSWER for N s` whole beside
    the frames, the best place, its ratio and the timer."""
    console = Console(width=80, force_terminal=True, color_system=None)
    progress = Progress(LiveLine(), console=console, auto_refresh=False)
    ev = {"best_place": "kitchen", "ratio": 0.33, "agreement": 0.9, "view_deg": 100.0}
    note = "NO ANSWER for 17 s (link try 2 of 4)"
    progress.add_task("job 29 localise", total=36, completed=7, job="job 29", note=note, **said(ev))
    with console.capture() as cap:
        console.print(progress.get_renderable())
    line = cap.get().rstrip("\n")
    assert (True, True, True) == (
        len(line) <= 80,
        line.startswith("job 29") and " 7/36 best kitchen  ratio 0.33  NO ANSWER for 17 s" in line,
        line.endswith(" 0:00:00"),
    ), line
