"""What a lab's script reads from robotctl, on a real robotd: the exit codes in every
--help and in docs/robotd.md (one table, robotd.exit_codes), the --json error codes of a
job robotd does not hold and of one ended already, `status`'s last decision (the sweep's
final one, with its job), and a localise's result JSON as docs/robotd.md describes it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from robotd.exit_codes import EXIT_CODES, epilog, markdown_table
from robotd.stack import Stack, free_port, request, wait_job
from tests.robotd.conftest import robotctl

pytestmark = pytest.mark.timeout(240)
ROOT = Path(__file__).resolve().parents[2]
COMMANDS = ("status", "sweep", "rotate", "stop", "jobs", "job", "cancel", "wait", "logs", "worker")


@pytest.mark.parametrize("command", ["", *COMMANDS])
def test_every_help_ends_with_the_exit_codes(command: str) -> None:
    """`robotctl --help` and each command's --help end with the exit codes, each of
    0-7, 130 and 141 on a line of its own."""
    r = robotctl(*([command] if command else []), "--help")
    listed = [int(line.split()[0]) for line in epilog().splitlines()[1:] if line[:6].strip()]
    assert (0, True, [0, 1, 2, 3, 4, 5, 6, 7, 130, 141]) == (
        r.returncode,
        r.stdout.rstrip().endswith(epilog()),
        listed,
    ), r.stdout


def test_the_docs_list_the_exit_codes_robotctl_has() -> None:
    """docs/robotd.md's exit code table is robotd.exit_codes' own."""
    docs = (ROOT / "docs" / "robotd.md").read_text()
    assert (True, 10) == (markdown_table() in docs, len(EXIT_CODES))


@pytest.mark.parametrize(
    ("command", "argument"),
    [("rotate", "deg"), ("rotate", "--no-wait"), ("job", "id"), ("cancel", "id"), ("wait", "id")],
)
def test_every_argument_has_help(command: str, argument: str) -> None:
    """The arguments a user reads --help for say what they are (`rotate`'s deg said
    nothing)."""
    text = robotctl(command, "--help").stdout
    line = next(x for x in text.splitlines() if x.startswith(f"  {argument} "))
    assert len(line.strip()) > len(argument) + 10, text


@pytest.fixture
def office(tmp_path: Path) -> Any:
    """A real robotd on the sim base in the demo office, with an insecure worker holding
    nothing yet (quick turns, no settling): (stack, socket)."""
    stack, port = Stack(tmp_path), free_port()
    stack.worker(stack.root / "places.sqlite", port, insecure=True)
    cfg = stack.robotd_config(
        "robotd",
        "sim://?world=demo&place=office&speed=8",
        "sim://?robot=sim",
        f"tcp://127.0.0.1:{port}",
        insecure=True,
        sweep={"settle_s": 0.0},
    )
    try:
        yield stack, stack.robotd(cfg)
    finally:
        stack.close()


def test_json_errors_tell_no_such_job_from_one_ended(office: Any) -> None:
    """`--json job 999` is code no_such_job and `--json cancel` of a job that has ended is
    already_ended (both were "job"), each exit 1."""
    _, sock = office
    wait_job(sock, request(sock, {"cmd": "rotate", "angle_deg": 10.0})["job"]["id"], 30.0)
    unknown = robotctl("--json", "job", "999", "--socket", str(sock))
    ended = robotctl("--json", "cancel", "1", "--socket", str(sock))
    assert (
        (1, {"ok": False, "code": "no_such_job", "error": "no job with id 999"}),
        (1, {"ok": False, "code": "already_ended", "error": "job 1 already succeeded"}),
    ) == (
        (unknown.returncode, json.loads(unknown.stdout)),
        (ended.returncode, json.loads(ended.stdout)),
    )


def test_status_shows_the_final_decision_of_a_sweep_that_ended_unknown(office: Any) -> None:
    """One place taught (no runner-up, so never confident), a --full localise: its frames
    say not_yet and its end unknown; `status` shows the end's, with its job (it showed the
    last frame's not_yet, job_id None)."""
    _, sock = office
    learn = robotctl(
        "sweep", "--learn", "office", "--visit", "A", "--frames", "6", "--socket", str(sock)
    )
    localise = robotctl("--json", "sweep", "--full", "--frames", "6", "--socket", str(sock))
    events = [json.loads(line) for line in localise.stdout.splitlines()]
    status = request(sock, {"cmd": "status"})["last_decision"]
    text = robotctl("status", "--socket", str(sock)).stdout.splitlines()[-1]
    assert (0, 6, "not_yet", "unknown", ("unknown", 2, "office")) == (
        learn.returncode,
        localise.returncode,
        [e for e in events if e["event"] == "decision"][-1]["status"],
        events[-1]["job"]["result"]["decision"]["status"],
        (status["status"], status["job_id"], status["best_place"]),
    ), localise.stdout
    assert text.startswith("last decision: unknown (best guess office), ratio ") and text.endswith(
        ", after 6 frames (job 2)"
    ), text


def test_a_localise_result_reads_as_the_docs_say(tmp_path: Path) -> None:
    """`robotctl --json sweep`'s last line: `.job.id`, `.job.state` and the decision's
    best_place, status, confidence and heading_deg, which is where the robot points at the
    end in the stored sweep's frame: degrees counter-clockwise from where the learn began
    (the sim's true headings: learnt from 40 deg, put down at 150)."""
    stack, port = Stack(tmp_path), free_port()
    stack.worker(stack.root / "places.sqlite", port, insecure=True)
    pose = tmp_path / "pose.json"

    def at(options: str, name: str) -> Path:
        cfg = stack.robotd_config(
            name,
            f"sim://?world=demo&speed=8&seed=3&pose_file={pose}&{options}",
            f"sim://?pose_file={pose}",
            f"tcp://127.0.0.1:{port}",
            insecure=True,
            sweep={"settle_s": 0.0},
        )
        return stack.robotd(cfg, name=name)

    try:
        sock = at("place=office&heading=40", "teacher")
        taught = [
            robotctl("sweep", "--learn", p, "--socket", str(sock)).returncode for p in ("office",)
        ]
        stack.stop("teacher")
        sock = at("place=kitchen&heading=10", "kitchen")
        taught.append(robotctl("sweep", "--learn", "kitchen", "--socket", str(sock)).returncode)
        stack.stop("kitchen")
        sock = at("place=office&x=0.2&heading=150", "robotd")
        r = robotctl("--json", "sweep", "--full", "--socket", str(sock))
        true_deg = json.loads(pose.read_text())["heading_deg"]
    finally:
        stack.close()
    job = json.loads(r.stdout.splitlines()[-1])["job"]
    d = job["result"]["decision"]
    off = (d["heading_deg"] - (true_deg - 40.0) + 180.0) % 360.0 - 180.0
    assert ([0, 0], 0, 1, "succeeded", "office", "confident", True) == (
        taught,
        r.returncode,
        job["id"],
        job["state"],
        d["best_place"],
        d["status"],
        0 < d["confidence"] <= 1 and 0 <= d["heading_deg"] < 360 and abs(off) < 6.0,
    ), (d, true_deg)
