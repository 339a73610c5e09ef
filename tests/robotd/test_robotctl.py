"""robotctl as a user meets it: refused arguments, a socket it cannot use, a closed stdout,
a job waiting for the worker, and robotd stopping under a job it follows."""

from __future__ import annotations

import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from robotd.control import ControlServer, EventBus
from robotd.robotctl import main
from robotd.stack import Stack, free_port, request, wait_for
from tests.robotd.conftest import robotctl

pytestmark = pytest.mark.timeout(120)
ROOT = Path(__file__).resolve().parents[2]


def test_an_empty_place_or_visit_name_is_a_usage_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`--learn ""` is refused (not run as a localise), and so is `--visit ""`, by name."""
    sock = ["--socket", str(tmp_path / "none.sock")]
    codes = [
        main(["sweep", "--learn", "", *sock]),
        main(["sweep", "--learn", "", "--visit", "B", *sock]),
        main(["sweep", "--learn", "k", "--visit", "", *sock]),
    ]
    err = capsys.readouterr().err
    assert ([2, 2, 2], 2, 1) == (
        codes,
        err.count("--learn needs a name, got an empty one"),
        err.count("--visit needs a name"),
    )


def test_a_socket_under_a_file_is_unreachable_with_a_message(tmp_path: Path) -> None:
    """A socket path under a file (not a folder) exits 3 with a message, no traceback."""
    (tmp_path / "file").write_text("")
    r = robotctl("status", "--socket", str(tmp_path / "file" / "control.sock"))
    assert (3, True, False) == (
        r.returncode,
        "a folder on that path is a file" in r.stderr,
        "Traceback" in r.stderr,
    ), r.stderr


def test_a_socket_path_that_is_a_file_says_it_is_no_socket(tmp_path: Path) -> None:
    """`--socket` naming a plain file exits 3 saying it is a file, not a socket (it said
    only "Connection refused")."""
    (tmp_path / "file").write_text("")
    r = robotctl("status", "--socket", str(tmp_path / "file"))
    want = (
        f"robotctl: robotd is not listening on {tmp_path / 'file'}: it is a file, not a socket"
        " (is --socket right?)"
    )
    assert (3, want) == (r.returncode, r.stderr.strip())


@pytest.mark.parametrize(
    "argv",
    [
        ["sweep", "--timeout", "0"],
        ["sweep", "--timeout", "-5"],
        ["sweep", "--timeout", "nan"],
        ["rotate", "90", "--timeout", "0"],
        ["wait", "1", "--timeout", "0"],
        ["worker", "--timeout", "0"],
        ["worker", "--timeout", "61"],
        ["sweep", "--frames", "0"],
        ["jobs", "--limit", "0"],
        ["jobs", "--limit", "-1"],
        ["logs", "--limit", "0"],
    ],
)
def test_a_timeout_or_count_out_of_range_is_a_usage_error_before_anything_is_asked(
    argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A --timeout, --frames or --limit of 0 or less (a --timeout of the worker check over
    60 s) exits 2 naming the option, and robotd is asked nothing: no job is queued."""
    asked: list[dict[str, Any]] = []

    def ask(req: dict[str, Any]) -> dict[str, Any]:
        asked.append(req)
        return {}

    srv = ControlServer(tmp_path / "c.sock", ask, EventBus(), group=None)
    srv.start()
    try:
        with pytest.raises(SystemExit) as exited:
            main([*argv, "--socket", str(srv.path)])
    finally:
        srv.close()
    err = capsys.readouterr().err
    assert (2, True, []) == (exited.value.code, f"error: argument {argv[-2]}: " in err, asked), err


def test_the_worker_checks_longest_timeout_is_robotds() -> None:
    """robotctl refuses a `worker --timeout` over robotd's own bound, no other."""
    from robotd.robotctl import WORKER_MAX_TIMEOUT_S
    from robotd.workercheck import MAX_TIMEOUT_S

    assert MAX_TIMEOUT_S == WORKER_MAX_TIMEOUT_S


def test_a_robotd_that_does_not_answer_is_unreachable(tmp_path: Path) -> None:
    """robotd stopped (SIGSTOP): `robotctl status` exits 3, as for a robotd not reachable
    (it exited 5, the code of a job that goes on past --timeout), saying it did not answer."""
    stack = Stack(tmp_path)
    cfg = stack.robotd_config(
        "robotd", "sim://", "sim://?robot=sim", "tcp://127.0.0.1:1", insecure=True
    )
    try:
        sock = stack.robotd(cfg)
        stack.procs["robotd"].send_signal(signal.SIGSTOP)
        try:
            r = robotctl("status", "--socket", str(sock))
        finally:
            stack.procs["robotd"].send_signal(signal.SIGCONT)
    finally:
        stack.close()
    want = "robotctl: robotd did not answer in time: no reply to 'status' within 5.0 s"
    assert (3, want) == (r.returncode, r.stderr.strip())


@pytest.fixture
def open_dir() -> Iterator[Path]:
    """A folder any user may enter (pytest's tmp_path is its owner's only)."""
    d = Path(tempfile.mkdtemp(prefix="robotctl-"))
    d.chmod(0o755)
    yield d
    shutil.rmtree(d, ignore_errors=True)


def test_a_user_outside_the_sockets_group_is_told_to_join_it(open_dir: Path) -> None:
    """robotctl as a user robotd's socket (0660) keeps out: exit 3, "permission denied on
    SOCKET: join group G", no traceback."""
    import grp

    srv = ControlServer(open_dir / "control.sock", lambda r: {}, EventBus(), group=None)
    srv.start()
    try:
        cmd = [sys.executable, "-m", "robotd.robotctl", "status", "--socket", str(srv.path)]
        if os.geteuid() == 0:  # root passes every permission: be nobody
            if shutil.which("setpriv") is None:
                pytest.skip("running as root and no setpriv to drop to another user")
            nobody = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"]
            probe = [*nobody, sys.executable, "-c", "import robotd.robotctl"]
            if subprocess.run(probe, capture_output=True, timeout=60, cwd=ROOT).returncode:
                # a checkout in a private folder (mktemp -d is 0700): nobody cannot even
                # import robotctl there, so the socket's permission is never reached
                pytest.skip(f"user nobody cannot read the checkout at {ROOT}")
            cmd = [*nobody, *cmd]
        else:
            srv.path.chmod(0)
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=ROOT)
        group = grp.getgrgid(srv.path.stat().st_gid).gr_name
    finally:
        srv.close()
    want = f"robotctl: permission denied on {srv.path}: join group {group} (docs/robotd.md)"
    assert (3, want) == (r.returncode, r.stderr.strip())


def test_a_closed_stdout_ends_robotctl_quietly(tmp_path: Path) -> None:
    """`robotctl --json jobs | head -c 0`: the reader gone, robotctl exits 141 with nothing on
    stderr (no BrokenPipe traceback, no "unreachable")."""
    jobs = [{"id": i, "kind": "rotate", "state": "succeeded"} for i in range(2000)]
    srv = ControlServer(tmp_path / "c.sock", lambda r: {"jobs": jobs}, EventBus(), group=None)
    srv.start()
    read, write = os.pipe()
    os.close(read)  # the reader is gone before robotctl writes
    try:
        r = subprocess.run(
            [sys.executable, "-m", "robotd.robotctl", "--json", "jobs", "--socket", str(srv.path)],
            stdout=write,
            stderr=subprocess.PIPE,
            text=True,
            timeout=60,
            cwd=ROOT,
        )
    finally:
        os.close(write)
        srv.close()
    assert (141, "") == (r.returncode, r.stderr)


def _lines(proc: subprocess.Popen[str]) -> queue.Queue[str]:
    q: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            q.put(line)

    threading.Thread(target=pump, daemon=True).start()
    return q


def _next_event(q: queue.Queue[str], event: str, timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        line = q.get(timeout=max(0.01, deadline - time.monotonic()))
        if line.strip() and json.loads(line).get("event") == event:
            return dict(json.loads(line))


def _in_the_office(stack: Stack, port: int, settle_s: float = 0.0, **sections: Any) -> Path:
    """robotd's config: the sim base in the demo world's office (quick turns, settling
    `settle_s` a frame), a worker without CURVE at `port`, and `sections` besides."""
    return stack.robotd_config(
        "robotd",
        "sim://?world=demo&place=office&speed=8",
        "sim://?robot=sim",
        f"tcp://127.0.0.1:{port}",
        insecure=True,
        sweep={"settle_s": settle_s},
        **sections,
    )


def test_robotctl_follows_a_job_through_a_worker_outage_to_its_end(tmp_path: Path) -> None:
    """A learn started while the worker is down: robotctl says the job waits for the worker
    (not failed), goes on following it, and exits 0 once the worker is back and the job done."""
    stack, port = Stack(tmp_path), free_port()
    cfg = _in_the_office(
        stack,
        port,
        worker={"reply_timeout_s": 1.0, "retries": 0, "decision_timeout_s": 3.0},
        jobs={"retry_after_s": 0.5, "max_attempts": 30},
    )
    try:
        sock = stack.robotd(cfg)
        cmd = ["sweep", "--learn", "office", "--visit", "T", "--frames", "3", "--json"]
        proc = subprocess.Popen(
            [sys.executable, "-m", "robotd.robotctl", *cmd, "--socket", str(sock)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )
        lines = _lines(proc)
        waiting = _next_event(lines, "job_waiting", 30.0)
        stack.worker(stack.root / "empty.sqlite", port, insecure=True)
        finished = _next_event(lines, "job_finished", 90.0)
        rc = proc.wait(30)
    finally:
        if "proc" in locals() and proc.poll() is None:
            proc.kill()
        stack.close()
    assert (True, "succeeded", 3, 0) == (
        "offload worker unavailable" in waiting["reason"],
        finished["job"]["state"],
        finished["job"]["result"]["frames"],
        rc,
    )


def _no_worker(stack: Stack, retry_after_s: float) -> Path:
    """robotd's config on the sim base with no worker at its endpoint: each try fails
    after 0.3 s, and a job is tried twice, `retry_after_s` apart."""
    return stack.robotd_config(
        "robotd",
        "sim://?speed=8",
        "sim://?robot=sim",
        f"tcp://127.0.0.1:{free_port()}",
        insecure=True,
        sweep={"settle_s": 0.0},
        worker={"reply_timeout_s": 0.3, "retries": 0},
        jobs={"retry_after_s": retry_after_s, "max_attempts": 2},
    )


def test_robotctl_says_a_job_waits_for_the_worker_in_words(tmp_path: Path) -> None:
    """Without --json the wait is said in words; after the last try the job fails (exit 1)."""
    stack = Stack(tmp_path)
    cfg = _no_worker(stack, retry_after_s=0.0)
    try:
        sock = stack.robotd(cfg)
        r = robotctl("sweep", "--socket", str(sock))
    finally:
        stack.close()
    assert (1, True, True) == (
        r.returncode,
        "waiting for the offload worker (attempt 1 of 2 failed" in r.stdout,
        "job 1 failed" in r.stdout,
    ), r.stdout + r.stderr


def test_robotctl_status_says_a_job_waits_for_the_worker_and_why(tmp_path: Path) -> None:
    """Between two tries of a job whose worker is away, `robotctl status` says the job waits
    for the worker, which try failed, when the next is and why, not "idle"."""
    stack = Stack(tmp_path)
    cfg = _no_worker(stack, retry_after_s=60.0)
    try:
        sock = stack.robotd(cfg)
        robotctl("sweep", "--no-wait", "--socket", str(sock))
        wait_for(lambda: request(sock, {"cmd": "status"})["state"] == "waiting", 30.0, "the wait")
        r = robotctl("status", "--socket", str(sock))
    finally:
        stack.close()
    first = r.stdout.splitlines()[:2]
    assert (0, True, True, True) == (
        r.returncode,
        first[0].startswith("robotd: waiting, up ") and first[0].endswith(" s, 0 queued"),
        first[1].startswith(
            "job 1 waiting for the offload worker (attempt 1 of 2 failed; robotd tries again in "
        ),
        "the frames so far are kept): offload worker unavailable: " in first[1],
    ), r.stdout + r.stderr


def test_robotd_status_is_waiting_from_the_failed_try_on(tmp_path: Path) -> None:
    """From the try that found no worker to the next, status says `waiting`, also while
    robotd checks why the worker did not answer (up to 2 s), never `idle`."""
    stack = Stack(tmp_path)
    cfg = _no_worker(stack, retry_after_s=60.0)
    states: list[str] = []
    try:
        sock = stack.robotd(cfg)
        robotctl("sweep", "--no-wait", "--socket", str(sock))
        deadline = time.monotonic() + 30
        while "waiting" not in states[-1:] and time.monotonic() < deadline:
            states.append(request(sock, {"cmd": "status"})["state"])
            time.sleep(0.05)
    finally:
        stack.close()
    # a state only when it changes: running while the try lasts, then waiting
    said = [s for i, s in enumerate(states) if i == 0 or states[i - 1] != s]
    assert ["running", "waiting"] == said[-2:] and "idle" not in said[1:], states


def _following_a_turn(
    tmp_path: Path, then: Any, as_typed: bool = False
) -> tuple[int, str, str, Any]:
    """`robotctl rotate 300` following its job on a real robotd (sim base, 3 s turn);
    `then(stack, sock)` once the base turns. Returns robotctl's exit code, stdout, stderr
    and what `then` gave."""
    stack = Stack(tmp_path)
    cfg = stack.robotd_config(
        "robotd", "sim://?speed=1", "sim://?robot=sim", "tcp://127.0.0.1:1", insecure=True
    )
    proc = None
    try:
        sock = stack.robotd(cfg)
        proc = subprocess.Popen(
            [sys.executable, "-m", "robotd.robotctl", "rotate", "300", "--socket", str(sock)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            # A shell's background job ignores SIGINT, and a child inherits that: as typed.
            preexec_fn=(lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)) if as_typed else None,
        )
        wait_for(lambda: request(sock, {"cmd": "status"})["base"]["moving"], 30.0, "the turn", 0.02)
        got = then(stack, sock, proc)
        out, err = proc.communicate(timeout=30)
        return proc.returncode, out, err, got
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
        stack.close()


def test_robotctl_exits_7_when_robotd_stops_under_its_job(tmp_path: Path) -> None:
    """SIGTERM to robotd mid-turn: robotctl says the job resumes at the next start with the
    rest of its turn (a rotate has no frames), exit 7."""
    code, out, err, _ = _following_a_turn(tmp_path, lambda stack, sock, proc: stack.stop("robotd"))
    assert (7, True) == (
        code,
        "job 1 interrupted: signal SIGTERM; robotd is stopping, and the job resumes with the"
        " rest of its turn when robotd starts again (robotctl wait 1 follows it then)"
        in " ".join(out.split()),
    ), out + err


def test_ctrl_c_says_the_job_goes_on_and_how_to_cancel_it(tmp_path: Path) -> None:
    """Ctrl-C of robotctl mid-turn: exit 130, a line saying robotd goes on with the job and
    the cancel command, no traceback; the job is still running in robotd."""

    def ctrl_c(stack: Stack, sock: Path, proc: subprocess.Popen[str]) -> str:
        time.sleep(1.0)  # robotd turns before robotctl has its reply: let it follow
        proc.send_signal(signal.SIGINT)
        proc.wait(30)
        return str(request(sock, {"cmd": "job", "id": 1})["job"]["state"])

    code, out, err, state = _following_a_turn(tmp_path, ctrl_c, as_typed=True)
    want = (
        "robotctl: stopped following job 1; robotd goes on with it (robotctl cancel 1 stops"
        " it, robotctl wait 1 follows it again)"
    )
    assert (130, want, "running") == (code, err.strip(), state), out + err


def test_ctrl_c_before_robotd_answers_says_the_job_may_be_queued(tmp_path: Path) -> None:
    """Ctrl-C while robotd has the sweep request but has not answered it: exit 130 and a
    line saying the job may be queued all the same and how to find it (was silent)."""
    asked = threading.Event()

    def slow(req: dict[str, Any]) -> dict[str, Any]:
        if req.get("cmd") == "sweep":
            asked.set()
            time.sleep(5)  # robotd slow to answer: the Ctrl-C comes first
        return {}

    srv = ControlServer(tmp_path / "c.sock", slow, EventBus(), group=None)
    srv.start()
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "robotd.robotctl", "sweep", "--socket", str(srv.path)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # as typed
        )
        assert asked.wait(30), "robotctl never asked for the sweep"
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        srv.close()
    want = (
        "robotctl: interrupted before robotd answered: the job may have been queued all the"
        " same (robotctl jobs shows it, robotctl cancel ID stops it)"
    )
    assert (130, want) == (proc.returncode, err.strip()), out + err


def test_robotd_killed_under_a_job_says_what_becomes_of_it(tmp_path: Path) -> None:
    """robotd SIGKILLed mid-turn: robotctl exits 3 saying robotd stopped during the job and
    that its next start resumes (or fails) it, no traceback."""

    def kill(stack: Stack, sock: Path, proc: subprocess.Popen[str]) -> None:
        time.sleep(1.0)  # robotd turns before robotctl has its reply: let it follow
        stack.kill("robotd")

    code, out, err, _ = _following_a_turn(tmp_path, kill)
    said = "during job 1: at robotd's next start the job resumes (or fails, with jobs.on_int"
    assert (3, True, False) == (code, said in err, "Traceback" in err), out + err


LONG_PLACE = "second-floor-east-wing-corridor-by-the-lifts-opposite-the-seminar-room"


def _learning_a_long_name(tmp_path: Path, stdout: Any) -> int:
    """`robotctl sweep --learn LONG_PLACE --frames 3` on a real robotd and worker, its stdout
    to `stdout`; returns its exit code."""
    stack, port = Stack(tmp_path), free_port()
    cfg = _in_the_office(stack, port)
    try:
        stack.worker(stack.root / "empty.sqlite", port, insecure=True)
        sock = stack.robotd(cfg)
        cmd = ["sweep", "--learn", LONG_PLACE, "--visit", "T", "--frames", "3"]
        return subprocess.run(
            [sys.executable, "-m", "robotd.robotctl", *cmd, "--socket", str(sock)],
            stdout=stdout,
            stderr=subprocess.PIPE,
            timeout=90,
            cwd=ROOT,
            check=False,
        ).returncode
    finally:
        stack.close()


def test_a_pipe_gets_a_whole_progress_line_per_frame(tmp_path: Path) -> None:
    """`robotctl sweep | tee log`: one whole line per frame (rich's live bar would be drawn
    once, at the end, cut to 80 columns), no cursor codes."""
    log = tmp_path / "log"
    with log.open("w") as out:
        rc = _learning_a_long_name(tmp_path, out)
    text = log.read_text()
    frames = [line.split("  ")[:2] for line in text.splitlines() if line.startswith("job 1")]
    assert (0, [[f"job 1 learn {LONG_PLACE}", f"{n}/3"] for n in (1, 2, 3)], False) == (
        rc,
        frames,
        "\x1b" in text,
    ), text


def _learning_on_a_terminal(tmp_path: Path, columns: int | None = None) -> tuple[int, str]:
    """`_learning_a_long_name` with its stdout a pseudo-terminal (`columns` wide, where
    given: as `stty cols`); its exit code and all it wrote there."""
    import fcntl
    import pty
    import struct
    import termios

    master, slave = pty.openpty()
    if columns is not None:
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, columns, 0, 0))
    chunks: list[bytes] = []

    def read() -> None:
        while True:
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO: the terminal's last writer closed it
                return
            if not chunk:
                return
            chunks.append(chunk)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        rc = _learning_a_long_name(tmp_path, slave)
    finally:
        os.close(slave)
        reader.join(10)
        os.close(master)
    return rc, b"".join(chunks).decode(errors="replace")


def test_a_terminal_keeps_the_live_progress_line(tmp_path: Path) -> None:
    """On a terminal the progress is rich's live bar, redrawn in place (cursor codes)."""
    rc, text = _learning_on_a_terminal(tmp_path)
    assert (0, True, True) == (rc, "\x1b[?25l" in text, "\x1b[2K" in text), text


def test_an_80_column_terminal_keeps_the_frame_count_and_the_timer(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A learn of a long place name on an 80-column terminal: the live line's last redraw
    has the job id, frames 3/3 and the elapsed time, the place name cut to make room (rich
    cut the frame count and the timer), and is no wider than the terminal."""
    import re

    monkeypatch.delenv("COLUMNS", raising=False)  # rich would take it over the terminal's
    rc, text = _learning_on_a_terminal(tmp_path, columns=80)
    drawn = [re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", x) for x in text.split("\x1b[2K")]
    last = [x.splitlines()[0] for x in drawn if x.startswith("job 1 learn")][-1]
    assert (0, True, True, True, True) == (
        rc,
        last.startswith("job 1 learn second-floor-") and "…" in last,
        " 3/3 " in last,
        re.search(r" \d:\d\d:\d\d$", last) is not None,
        len(last) <= 80,
    ), last


def test_jobs_says_what_each_finished_job_did(tmp_path: Path) -> None:
    """`robotctl jobs`'s result column: the place a localise named, the visit a learn
    stored (and its look-alike), the turn a rotate made, a failed job's error."""
    jobs = [
        {"id": 1, "kind": "learn", "state": "succeeded", "params": {"place": "lab", "visit": "A"},
         "progress": {}, "result": {"frames": 36, "stored": {"lookalike": "office"}}},
        {"id": 2, "kind": "localise", "state": "succeeded", "params": {"full": False},
         "progress": {}, "result": {"frames": 3, "decision": {"best_place": "lab",
                                                            "status": "confident"}}},
        {"id": 3, "kind": "rotate", "state": "succeeded", "params": {"angle_deg": 90.0},
         "progress": {}, "result": {"turned_deg": 89.6}},
        {"id": 4, "kind": "rotate", "state": "failed", "params": {"angle_deg": 90.0},
         "progress": {}, "error": "safety stop: e-stop pressed"},
    ]  # fmt: skip
    srv = ControlServer(tmp_path / "c.sock", lambda r: {"jobs": jobs}, EventBus(), group=None)
    srv.start()
    try:
        r = subprocess.run(
            [sys.executable, "-m", "robotd.robotctl", "jobs", "--socket", str(srv.path)],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=ROOT,
            env={**os.environ, "COLUMNS": "200"},
        )
    finally:
        srv.close()
    rows = [" ".join(line.split()) for line in r.stdout.splitlines()]
    said = [next((x for x in rows if x.startswith(f"│ {i} ")), "") for i in (1, 2, 3, 4)]
    assert [  # no times in these canned jobs: their `when` is empty
        "│ 1 │ learn │ succeeded │ │ lab/A │ 36 │ stored, looks like office │",
        "│ 2 │ localise │ succeeded │ │ │ 3 │ lab (confident) │",
        "│ 3 │ rotate │ succeeded │ │ +90 deg │ │ turned +89.6 deg │",
        "│ 4 │ rotate │ failed │ │ +90 deg │ │ safety stop: e-stop pressed │",
    ] == said, r.stdout + r.stderr
