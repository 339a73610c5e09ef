"""The Daemon on the sim base and sim camera, driven by its one-iteration loop; and the
robotd process under a fake systemd notify socket."""

from __future__ import annotations

import os
import re
import signal
import socket
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from robotd.inprocess import InProcess
from robotd.jobs import JobStore
from robotd.settings import load_settings
from robotd.stack import Stack, free_port, wait_for

pytestmark = pytest.mark.timeout(120)


KITCHEN = "sim://?world=demo&place=kitchen&speed=4&heading=37"


def deaf_robotd(
    tmp_path: Path, worker: dict[str, Any], sim: str = KITCHEN, **sections: dict[str, Any]
) -> InProcess:
    """robotd in-process on the sim base put down at `sim`, its worker endpoint one nobody
    listens on, with `worker` (its timeouts) and the other `sections` set."""
    cfg = Stack(tmp_path).robotd_config(
        "d",
        "sim://",
        "sim://?robot=sim",
        f"tcp://127.0.0.1:{free_port()}",
        insecure=True,
        worker=worker,
        sweep={"settle_s": 0.0},
        **sections,
    )
    return InProcess(load_settings(cfg), sim)


@pytest.fixture
def rp(tmp_path: Path) -> Any:
    """robotd in-process on the sim base; the worker endpoint has nobody listening."""
    r = deaf_robotd(
        tmp_path,
        {"reply_timeout_s": 0.3, "retries": 0},
        jobs={"retry_after_s": 0.0, "max_attempts": 2},
    )
    yield r
    r.close()


def test_rotate_job_turns_the_base(rp: Any) -> None:
    """A rotate job of 90 degrees turns the base by about 90 degrees."""
    job = rp.run("rotate", angle_deg=90.0)
    assert ("succeeded", 90) == (job.state, round(job.result["turned_deg"] / 5) * 5)


def test_safety_fault_fails_the_job(rp: Any) -> None:
    """With the e-stop pressed a job fails with a safety-stop reason."""
    rp.daemon.base.inject_fault("estop")
    job = rp.run("rotate", angle_deg=30.0)
    assert ("failed", True) == (job.state, job.error.startswith("safety stop"))


def test_stop_cancels_a_turn_in_progress(rp: Any) -> None:
    """`stop` from another thread ends a running turn at once; the job is cancelled."""
    job = rp.store.enqueue("rotate", {"angle_deg": 300.0})
    t = threading.Thread(target=rp.daemon.run_once)
    t.start()
    while not rp.daemon.base.status().moving:
        time.sleep(0.005)
    reply = rp.daemon.handle({"cmd": "stop"})
    t.join(5.0)
    assert (False, "cancelled", job.id) == (
        t.is_alive(),
        rp.store.get(job.id).state,
        reply["job_id"],
    )


def test_cancel_of_the_running_rotate_ends_its_turn_at_once(rp: Any) -> None:
    """`cancel` of the running job ends a turn in progress (as `stop` does), not only at the
    next step: a rotate 300 cancelled as it starts turns far less than 300 deg."""
    job = rp.store.enqueue("rotate", {"angle_deg": 300.0})
    before = rp.daemon.base.status().pose.heading_deg
    t = threading.Thread(target=rp.daemon.run_once)
    t.start()
    while not rp.daemon.base.status().moving:
        time.sleep(0.005)
    rp.daemon.handle({"cmd": "cancel", "id": job.id})
    t.join(5.0)
    turned = (rp.daemon.base.status().pose.heading_deg - before) % 360.0
    assert (False, "cancelled", "cancelled by robotctl cancel", True) == (
        t.is_alive(),
        rp.store.get(job.id).state,
        rp.store.get(job.id).error,
        turned < 90.0,
    ), turned


def test_stop_cancels_waiting_jobs(rp: Any) -> None:
    """`stop` also cancels queued jobs, so nothing moves next."""
    job = rp.store.enqueue("rotate", {"angle_deg": 10.0})
    rp.daemon.handle({"cmd": "stop"})
    assert "cancelled" == rp.store.get(job.id).state


def test_unreachable_worker_keeps_the_job_for_a_retry(rp: Any) -> None:
    """A sweep whose worker does not answer goes back to interrupted, frames spooled."""
    job = rp.run("localise")
    assert ("interrupted", True) == (job.state, "worker unavailable" in (job.error or ""))


def test_unreachable_worker_fails_after_max_attempts(rp: Any) -> None:
    """After jobs.max_attempts tries the sweep fails with the reason."""
    job = rp.run("localise")
    assert rp.daemon.run_once()
    got = rp.store.get(job.id)
    assert ("failed", 2) == (got.state, got.attempts)


def test_unknown_command_is_refused(rp: Any) -> None:
    """An unknown control command is a ValueError (a bad_request reply)."""
    with pytest.raises(ValueError, match="unknown command"):
        rp.daemon.handle({"cmd": "dance"})


def test_visit_without_place_is_refused(rp: Any) -> None:
    """`sweep` with a visit but no place is refused."""
    with pytest.raises(ValueError, match="visit needs place"):
        rp.daemon.handle({"cmd": "sweep", "visit": "A"})


def test_stop_on_is_checked_and_kept_with_the_job(rp: Any) -> None:
    """`sweep` may ask a localise to stop on the area; any other value, or asking it of a
    learn, is refused by name."""
    job = rp.daemon.handle({"cmd": "sweep", "stop_on": "area"})["job"]
    assert ("localise", "area") == (job["kind"], job["params"]["stop_on"])
    with pytest.raises(ValueError, match=r"stop_on must be one of \['place', 'area'\], got 'room'"):
        rp.daemon.handle({"cmd": "sweep", "stop_on": "room"})
    with pytest.raises(ValueError, match="stop_on is for localising"):
        rp.daemon.handle({"cmd": "sweep", "place": "kitchen", "stop_on": "area"})


def test_a_coarse_sweep_is_checked_and_kept_with_the_job(rp: Any) -> None:
    """`sweep` may ask a localise to look round coarse first; a step that is no multiple of
    the sweep's, or asking it of a learn, is refused by name when asked, not when run."""
    job = rp.daemon.handle({"cmd": "sweep", "coarse_deg": 30})["job"]
    assert ("localise", 30.0) == (job["kind"], job["params"]["coarse_deg"])
    with pytest.raises(ValueError, match="coarse_deg 25 is not a multiple of the sweep's step 10"):
        rp.daemon.handle({"cmd": "sweep", "coarse_deg": 25})
    with pytest.raises(ValueError, match="coarse_deg is for localising"):
        rp.daemon.handle({"cmd": "sweep", "place": "kitchen", "coarse_deg": 30})


def test_sweep_request_queues_a_learn_job(rp: Any) -> None:
    """`sweep` with a place queues a learn job for that place and visit."""
    job = rp.daemon.handle({"cmd": "sweep", "place": "kitchen", "visit": "B"})["job"]
    assert ("learn", "kitchen", "B") == (
        job["kind"],
        job["params"]["place"],
        job["params"]["visit"],
    )


def _notify_socket(tmp_path: Path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(tmp_path / "notify.sock"))
    s.settimeout(30.0)
    return s


def test_robotd_notifies_systemd_and_stops_cleanly(tmp_path: Path) -> None:
    """robotd sends READY=1 and WATCHDOG=1, and on SIGTERM STOPPING=1 and exits 0."""
    stack = Stack(tmp_path)
    listener = _notify_socket(tmp_path)
    cfg = stack.robotd_config(
        "robotd",
        "sim://?speed=4",
        "sim://?robot=sim",
        f"tcp://127.0.0.1:{free_port()}",
        insecure=True,
    )
    text = cfg.read_text().replace("watchdog_s = 0.0", "") + "watchdog_s = 0.4\n"
    cfg.write_text("watchdog_s = 0.4\n" + text.replace("watchdog_s = 0.4\n", ""))
    stack.env["NOTIFY_SOCKET"] = str(tmp_path / "notify.sock")
    proc = stack.start("robotd", ["-m", "robotd.main", "--config", str(cfg)])
    try:
        seen: list[str] = []
        while "WATCHDOG=1" not in seen or "READY=1" not in seen:
            seen += listener.recv(4096).decode().splitlines()
        proc.send_signal(signal.SIGTERM)
        while "STOPPING=1" not in seen:
            seen += listener.recv(4096).decode().splitlines()
        rc = proc.wait(20)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        listener.close()
    assert (0, True, True) == (
        rc,
        "READY=1" in seen,
        seen.index("READY=1") < seen.index("STOPPING=1"),
    )


def test_robotctl_against_a_robotd_process(tmp_path: Path) -> None:
    """robotctl rotate, jobs and logs --json against robotd: the job's summary line in the
    log carries its job id."""
    import json
    import subprocess
    import sys

    stack = Stack(tmp_path)
    cfg = stack.robotd_config(
        "robotd",
        "sim://?speed=4",
        "sim://?robot=sim",
        f"tcp://127.0.0.1:{free_port()}",
        insecure=True,
    )
    try:
        sock = stack.robotd(cfg)

        def ctl(*args: str) -> Any:
            r = subprocess.run(
                [sys.executable, "-m", "robotd.robotctl", *args, "--json", "--socket", str(sock)],
                capture_output=True,
                text=True,
                timeout=60,
            )
            return r.returncode, [json.loads(x) for x in r.stdout.splitlines()]

        rc, out = ctl("rotate", "30")
        job_id = out[-1]["job"]["id"]
        _, jobs = ctl("jobs")
        _, logs = ctl("logs")
    finally:
        stack.close()
    summary = [e for e in logs if e.get("message") == "job_summary"]
    assert (0, "succeeded", job_id) == (rc, jobs[0]["jobs"][0]["state"], summary[-1]["job_id"])


def _events(q: Any) -> list[dict[str, Any]]:
    out = []
    while not q.empty():
        out.append(q.get())
    return out


def test_a_job_waiting_for_the_worker_is_not_reported_finished(rp: Any) -> None:
    """A sweep whose worker does not answer is published as waiting (attempt 1 of 2), not
    as finished; only the last try's failure is a job_finished."""
    q = rp.bus.subscribe()
    job = rp.run("localise")
    first = [e["event"] for e in _events(q) if e.get("event", "").startswith("job_")]
    assert rp.daemon.run_once()
    last = [e for e in _events(q) if e.get("event") == "job_finished"]
    assert (["job_started", "job_waiting"], "failed") == (first, last[0]["job"]["state"])
    assert job.id == last[0]["job"]["id"]


def test_shutdown_mid_turn_publishes_the_job_interrupted_not_finished(rp: Any) -> None:
    """SIGTERM's shutdown() during a turn marks the job interrupted, not failed, and
    publishes it as job_interrupted (it resumes next start), not job_finished."""
    q = rp.bus.subscribe()
    job = rp.store.enqueue("rotate", {"angle_deg": 300.0})
    t = threading.Thread(target=rp.daemon.run_once)
    t.start()
    while not rp.daemon.base.status().moving:
        time.sleep(0.005)
    rp.daemon.shutdown("signal SIGTERM")
    t.join(5.0)
    ends = [e for e in _events(q) if e["event"] in ("job_finished", "job_interrupted")]
    assert [("job_interrupted", job.id, "interrupted", "signal SIGTERM")] == [
        (e["event"], e["job_id"], e["state"], e["reason"]) for e in ends
    ]
    assert "interrupted" == rp.store.get(job.id).state


@pytest.mark.parametrize(
    ("req", "message"),
    [
        ({"place": ""}, "bad place name ''"),
        ({"place": "kitchen/B"}, "bad place name 'kitchen/B'"),
        ({"place": "kitchen", "visit": ""}, "bad visit name ''"),
        ({"place": "kitchen", "visit": "my visit"}, "bad visit name 'my visit'"),
        ({"place": 3}, "place must be a string"),
    ],
)
def test_a_name_the_worker_would_refuse_is_refused_when_asked(
    rp: Any, req: dict[str, Any], message: str
) -> None:
    """A learn's place or visit name against the worker's rule (vision.names) is refused at
    queue time, in words, and nothing is queued."""
    with pytest.raises(ValueError, match=re.escape(message)):
        rp.daemon.handle({"cmd": "sweep", **req})
    assert [] == rp.store.list()


@pytest.mark.parametrize(
    ("req", "message"),
    [
        ({"frames": 1000}, "sweep: frames: Input should be less than or equal to 360"),
        ({"frames": 0}, "sweep: frames: Input should be greater than or equal to 1"),
        ({"frames": -1}, "sweep: frames: Input should be greater than or equal to 1"),
        ({"frames": "many"}, "sweep: frames: Input should be a valid integer"),
        ({"step_deg": 0}, "sweep: step_deg: Input should be greater than 0"),
        ({"coarse_deg": 360}, "sweep: coarse_deg: Input should be less than 360"),
        ({"step_deg": 20, "frames": 18}, "coarse_deg 30 is not a multiple of the sweep's step 20"),
        (
            {"step_deg": 20, "coarse_deg": 60},
            "frames (36) x step_deg (20) turns 720 deg: a sweep turns at most once round "
            "(at step_deg 20, frames <= 18)",
        ),
        ({"place": "k", "visit": "A", "frames": 40}, "turns 400 deg"),
        ({"frames": 25, "step_deg": 15, "coarse_deg": 0}, "turns 375 deg"),
    ],
)
def test_a_sweeps_frames_and_steps_are_checked_by_the_settings_rule(
    rp: Any, req: dict[str, Any], message: str
) -> None:
    """A sweep request's frames, step_deg and coarse_deg go through SweepSection over the
    sweep settings: refused naming the field, nothing queued."""
    with pytest.raises(ValueError, match=re.escape(message)):
        rp.daemon.handle({"cmd": "sweep", **req})
    assert [] == rp.store.list()


def test_a_short_sweep_and_a_learn_with_its_own_step_are_allowed(rp: Any) -> None:
    """Fewer frames than sweep.min_frames is a short sweep, not an error; a learn's step is
    not held to the localise's coarse_deg."""
    short = rp.daemon.handle({"cmd": "sweep", "frames": 2})["job"]
    req = {"cmd": "sweep", "place": "k", "visit": "A", "step_deg": 20, "frames": 18}
    learn = rp.daemon.handle(req)["job"]
    assert (2, 20.0, None) == (
        short["params"]["frames"],
        learn["params"]["step_deg"],
        learn["params"].get("coarse_deg"),
    )


@pytest.mark.parametrize("cmd", ["jobs", "logs"])
@pytest.mark.parametrize("limit", [0, -1, "5", 2.5, True])
def test_a_listing_limit_is_a_whole_number_above_zero(rp: Any, cmd: str, limit: Any) -> None:
    """jobs' and logs' `limit` is the newest so many: 0 or below is refused naming it (0
    listed no jobs and the whole log, -1 every job), as is anything but a whole number."""
    with pytest.raises(
        ValueError, match=re.escape(f"limit must be a whole number above 0, got {limit!r}")
    ):
        rp.daemon.handle({"cmd": cmd, "limit": limit})
    rp.daemon.handle({"cmd": "sweep", "frames": 2})
    rp.daemon.handle({"cmd": "sweep", "frames": 2})
    listed = rp.daemon.handle({"cmd": cmd, "limit": 1})["jobs" if cmd == "jobs" else "lines"]
    assert len(listed) <= 1 and (cmd == "logs" or len(listed) == 1)


def test_a_sweep_of_zero_frames_is_not_turned_into_the_default(rp: Any) -> None:
    """frames 0 in a job's params fails the job by name, not a 36-frame sweep; the job's
    error is what a user reads (robotctl), without the Python class it was raised as."""
    job = rp.run("localise", frames=0)
    assert ("failed", True) == (job.state, (job.error or "").startswith("sweep of 0 frames"))


def test_rotate_reports_the_turn_made_unwrapped(rp: Any) -> None:
    """A full turn reads 360 deg turned (not 0), 270 reads 270 (not -90)."""
    got = [round(rp.run("rotate", angle_deg=a).result["turned_deg"] / 10) * 10 for a in (360, 270)]
    assert [360, 270] == got


def test_turned_deg_unwraps_near_the_command() -> None:
    """The heading change plus the whole turns nearest the command."""
    from robotd.headings import turned_deg

    assert [360.5, 270.0, -359.0, 9.8] == [
        round(turned_deg(c, d), 1) for c, d in ((360, 0.5), (270, -90), (-360, 1.0), (10, 9.8))
    ]


def test_status_shows_the_link_and_the_running_jobs_frames_now(tmp_path: Path) -> None:
    """`status` reports the base's link up with the snapshot's age, and the running job's
    frames from the store, not those it was claimed with."""
    rp = deaf_robotd(
        tmp_path, {"reply_timeout_s": 4.0, "retries": 0}, "sim://?world=demo&place=kitchen&speed=8"
    )
    job = rp.store.enqueue("localise", {"full": False})
    t = threading.Thread(target=rp.daemon.run_once)
    t.start()
    try:
        # the worker never answers: the sweep waits for frame 2's decision (min_frames 3)
        deadline = time.monotonic() + 30
        while rp.store.get(job.id).progress.get("frames_sent", 0) < 3:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        st = rp.daemon.handle({"cmd": "status"})
    finally:
        rp.daemon.shutdown("test over")
        t.join(30)
        rp.close()
    assert ("up", True, 3) == (
        st["base"]["link"],
        st["base"]["status_age_s"] < 2.0,
        st["job"]["progress"]["frames_sent"],
    )


def test_status_says_the_link_is_down_once_the_robot_is_gone(tmp_path: Path) -> None:
    """With the ARCOS emulator killed, `status` says the link is down as soon as the base
    knows (no SIP for its link_timeout_ms, 1 s: not the 2 s a snapshot takes to be stale),
    why (the link's loss, then the last reconnect try's error), and how long since the last
    status; robotctl shows that, not a healthy base."""
    from robotd.status_view import base_line

    stack = Stack(tmp_path)
    try:
        url, pose = stack.emulator(free_port(), "kitchen")
        cfg = stack.robotd_config(
            "ar", url, f"sim://?pose_file={pose}", "tcp://127.0.0.1:1", insecure=True
        )
        rp = InProcess(load_settings(cfg), url)
        try:
            up = rp.daemon.handle({"cmd": "status"})["base"]
            stack.kill("emulator")
            wait_for(
                lambda: rp.daemon.handle({"cmd": "status"})["base"]["link"] == "down",
                10.0,
                "the link down",
            )
            down = rp.daemon.handle({"cmd": "status"})["base"]
        finally:
            rp.close()
    finally:
        stack.close()
    assert ("up", "down", True) == (up["link"], down["link"], down["status_age_s"] < 2.0)
    assert f"LINK DOWN (link to the robot on {url.split('//')[1]} is down (reconnecting): " in (
        base_line(down)
    ), base_line(down)


def _curve_robotd(stack: Stack, retry_after_s: float) -> InProcess:
    """robotd in-process over CURVE, its worker endpoint one nobody listens on, each try
    0.3 s, a job tried twice `retry_after_s` apart."""
    cfg = stack.robotd_config(
        "k",
        "sim://",
        "sim://?robot=sim",
        f"tcp://127.0.0.1:{free_port()}",
        worker={"reply_timeout_s": 0.3, "retries": 0},
        jobs={"retry_after_s": retry_after_s, "max_attempts": 2},
        sweep={"settle_s": 0.0},
    )
    return InProcess(load_settings(cfg), "sim://?world=demo&place=kitchen&speed=8")


def test_unreachable_worker_with_curve_hints_at_the_keys(tmp_path: Path) -> None:
    """Over CURVE, a worker that does not answer may be one whose keys do not match: the
    job's reason says which settings to check."""
    stack = Stack(tmp_path)
    rp = _curve_robotd(stack, retry_after_s=0.0)
    try:
        job = rp.run("localise")
    finally:
        rp.close()
    hint = (
        "check worker.server_public_key ({}) matches the worker's worker.key and that the "
        "worker authorises this robot's key (offload keys add)"
    ).format(stack.root / "keys" / "worker.key")
    assert hint in (job.error or ""), job.error
    # One hint, robotd's: the client's general one ("does it hold this robot's key?") is
    # replaced, not repeated beside it.
    assert "does it hold" not in (job.error or ""), job.error
    assert (job.error or "").startswith("offload worker unavailable: no offload worker answered")


def test_the_key_hint_goes_once_the_link_check_finds_nothing_listening(tmp_path: Path) -> None:
    """Over CURVE, once the check within the wait finds nothing listening at the endpoint
    (no key was tried), the waiting job's reason, in robotctl's events and the job store,
    no longer sends the lab to its keys."""
    rp = _curve_robotd(Stack(tmp_path), retry_after_s=30.0)
    try:
        q = rp.bus.subscribe()
        job = rp.store.enqueue("localise")
        t = threading.Thread(target=rp.daemon.run_once)
        t.start()
        waiting: list[dict[str, Any]] = []
        deadline = time.monotonic() + 20
        while not waiting:
            assert time.monotonic() < deadline
            waiting = [e for e in _events(q) if e.get("event") == "job_waiting"]
            time.sleep(0.05)
        stored = rp.store.get(job.id)
        rp.daemon.shutdown("signal SIGTERM")
        t.join(10)
    finally:
        rp.close()
    (event,) = waiting
    assert ["no_listener"] == [r["kind"] for r in event["link"]]
    assert event["reason"].endswith("; is `offload serve` running there?"), event["reason"]
    assert (event["reason"], "interrupted") == (stored.error, stored.state)


def test_a_sweep_failed_after_a_crash_says_its_frames_and_leaves_no_spool(tmp_path: Path) -> None:
    """With jobs.on_interrupted = "fail", a sweep a crash left running is failed at start
    with the frames it had sent, and its spooled frames are removed."""
    from offload.spool import Spool

    stack = Stack(tmp_path)
    cfg = stack.robotd_config(
        "f",
        "sim://",
        "sim://?robot=sim",
        f"tcp://127.0.0.1:{free_port()}",
        insecure=True,
        jobs={"on_interrupted": "fail"},
    )
    s = load_settings(cfg)
    store = JobStore(s.jobs_db)
    job = store.enqueue("localise")
    store.claim_next()
    store.set_progress(job.id, {"frames_sent": 9, "start_heading_deg": 0.0})
    store.close()  # the crash
    Spool(s.spool_dir).open_sweep(job.params["sweep_id"], "localise", None, None)
    assert [job.params["sweep_id"]] == Spool(s.spool_dir).sweeps()
    rp = InProcess(s, "sim://")
    try:
        got = rp.store.get(job.id)
    finally:
        rp.close()
    assert ("failed", True, []) == (
        got.state,
        "after 9 frames sent" in (got.error or ""),
        Spool(s.spool_dir).sweeps(),
    )


def test_shutdown_while_waiting_for_the_worker_ends_the_wait_at_once(tmp_path: Path) -> None:
    """SIGTERM while a sweep waits for a worker that does not answer: the job is left to
    resume (interrupted) within a second or two, not after the client's retries
    (reply_timeout_s x (retries + 1), 20 s here), so systemd never needs SIGKILL."""
    r = deaf_robotd(tmp_path, {"reply_timeout_s": 5.0, "retries": 3})
    try:
        q = r.bus.subscribe()
        job = r.store.enqueue("localise", {"full": False})
        t = threading.Thread(target=r.daemon.run_once)
        t.start()
        deadline = time.monotonic() + 30
        while not any(e.get("event") == "job_started" for e in _events(q)):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(1.0)  # the first frame sent: the client waits for its reply
        t0 = time.monotonic()
        r.daemon.shutdown("signal SIGTERM")
        t.join(10.0)
        took = time.monotonic() - t0
        assert (False, "interrupted") == (t.is_alive(), r.store.get(job.id).state)
        assert took < 2.0
    finally:
        r.close()


def test_a_learn_cancelled_while_its_end_waits_says_the_worker_may_store_it(
    tmp_path: Path,
) -> None:
    """A learn cancelled while it waits for the worker's answer to its end is cancelled
    saying the worker may store the visit all the same, and how to take it out."""
    r = deaf_robotd(tmp_path, {"reply_timeout_s": 5.0, "retries": 0, "decision_timeout_s": 5.0})
    try:
        job = r.store.enqueue("learn", {"place": "kitchen", "visit": "B", "frames": 3})
        t = threading.Thread(target=r.daemon.run_once)
        t.start()
        deadline = time.monotonic() + 30
        while not r.store.get(job.id).progress.get("ending"):
            assert time.monotonic() < deadline
            time.sleep(0.02)
        r.daemon.handle({"cmd": "cancel", "id": job.id})
        t.join(5.0)
        assert (False, "cancelled") == (t.is_alive(), r.store.get(job.id).state)
        assert (
            "cancelled by robotctl cancel after the sweep's end was sent: the worker may store "
            "kitchen/B all the same (`offload db stats` on the worker shows it; `offload db "
            "remove kitchen/B` takes it out)"
        ) == r.store.get(job.id).error
    finally:
        r.close()
