"""Durability and recovery: robotd cut short at each point of a job (in-process, its store
and spool left as a SIGKILL leaves them, then a new robotd on the same state directory), a
damaged or full spool, cancel and stop of a job that was interrupted."""

from __future__ import annotations

import os
import re
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from offload.spool import Spool
from robotd.headings import wrap_deg
from robotd.inprocess import InProcess
from robotd.jobs import Job, JobStore
from robotd.settings import Settings, load_settings
from robotd.stack import Stack, free_port

pytestmark = pytest.mark.timeout(60)

KITCHEN = "sim://?world=demo&place=kitchen&speed=8&heading=0&seed=3"
OFFICE = "sim://?world=demo&place=office&speed=8&heading=0&seed=3"


def _settings(tmp_path: Path, endpoint: str | None = None, **sections: Any) -> Settings:
    """robotd's settings on the sim base; its worker at `endpoint` (none listening unless
    given), answering within 0.3 s or not at all (no retries)."""
    worker = {"reply_timeout_s": 0.3, "retries": 0, **sections.pop("worker", {})}
    cfg = Stack(tmp_path).robotd_config(
        "r",
        "sim://",
        "sim://?robot=sim",
        endpoint or f"tcp://127.0.0.1:{free_port()}",
        insecure=True,
        worker=worker,
        sweep={"settle_s": 0.0},
        jobs={"retry_after_s": 0.0, "max_attempts": 3, **sections.pop("jobs", {})},
        **sections,
    )
    return load_settings(cfg)


@pytest.fixture
def s(tmp_path: Path) -> Settings:
    return _settings(tmp_path)


def _interrupted_sweep(s: Settings) -> int:
    """A localise whose worker did not answer: interrupted, its first frame spooled."""
    rp = InProcess(s, KITCHEN)
    try:
        job = rp.run("localise")
    finally:
        rp.close()
    assert "interrupted" == job.state
    return job.id


def _crashed_sweep(s: Settings, frames: int = 2) -> tuple[int, str]:
    """A localise left `running` with `frames` frames spooled and its progress written, as
    a SIGKILL leaves it; returns (job id, sweep id)."""
    store = JobStore(s.jobs_db)
    job = store.enqueue("localise", {"full": True, "frames": 6})
    store.claim_next()
    store.set_progress(job.id, {"frames_sent": frames, "start_heading_deg": 0.0})
    store.close()
    sweep_id = job.params["sweep_id"]
    from offload.protocol import Frame

    sp = Spool(s.spool_dir)
    sp.open_sweep(sweep_id, "localise", None, None)
    for seq in range(frames):
        f = Frame(sweep_id=sweep_id, seq=seq, mode="localise", heading_deg=10.0 * seq,
                  width=2, height=2, nbytes=4)  # fmt: skip
        sp.put(f, b"abcd")
    return job.id, sweep_id


def _resume(s: Settings, job_id: int) -> Any:
    """Start robotd on the state directory, run the next job; returns the job as stored."""
    rp = InProcess(s, KITCHEN)
    try:
        rp.daemon.run_once()
        return rp.store.get(job_id)
    finally:
        rp.close()


def _killed_before_finish(s: Settings, kind: str, **params: Any) -> tuple[int, Any]:
    """Run a `kind` job to its end but not its finish, as robotd SIGKILLed just before it
    records the result; returns (job id, the result it would have recorded)."""
    rp = InProcess(s, KITCHEN)
    try:
        job = rp.store.enqueue(kind, params)
        claimed = rp.store.claim_next()
        assert claimed is not None
        return job.id, rp.daemon.executor.run(claimed)
    finally:
        rp.close()


# --- cancel and stop of an interrupted sweep ------------------------------------------------
def test_cancelling_an_interrupted_sweep_removes_its_spooled_frames(s: Settings) -> None:
    """`robotctl cancel` of a sweep waiting to resume removes its spool folder."""
    job_id = _interrupted_sweep(s)
    rp = InProcess(s, KITCHEN)
    try:
        rp.daemon.handle({"cmd": "cancel", "id": job_id})
    finally:
        rp.close()
    assert [] == Spool(s.spool_dir).folders()


def test_stop_removes_the_spooled_frames_of_the_sweeps_it_cancels(s: Settings) -> None:
    """`robotctl stop` cancels an interrupted sweep and removes its spool folder."""
    _interrupted_sweep(s)
    rp = InProcess(s, KITCHEN)
    try:
        rp.daemon.handle({"cmd": "stop"})
    finally:
        rp.close()
    assert [] == Spool(s.spool_dir).folders()


def test_orphan_spool_folders_are_removed_at_start(s: Settings) -> None:
    """At start robotd removes spooled sweeps no unfinished job holds (a crash between a
    job's end and its spool's removal), keeps an interrupted job's, and leaves anything in
    the spool that is not named like a sweep."""
    kept = _interrupted_sweep(s)
    sp = Spool(s.spool_dir)
    sp.open_sweep("0123456789abcdef", "localise", None, None)  # its job ended long ago
    (sp.root / "fedcba9876543210").mkdir()  # a crash came before its sweep.json
    (sp.root / "lost+found").mkdir()
    (sp.root / ".notes").write_text("not robotd's")
    InProcess(s, KITCHEN).close()
    store = JobStore(s.jobs_db)
    try:
        kept_sweep = store.get(kept).params["sweep_id"]
    finally:
        store.close()
    assert ([kept_sweep], sorted([".notes", "lost+found", kept_sweep])) == (
        Spool(s.spool_dir).folders(),
        sorted(p.name for p in sp.root.iterdir()),
    )


# --- rotate: never turned twice --------------------------------------------------------------
def test_a_rotate_resumed_after_a_shutdown_turns_only_what_was_left(tmp_path: Path) -> None:
    """On the ARCOS emulator (its odometry kept across robotd's restart), a rotate 300
    stopped by SIGTERM's shutdown after about 100 deg and resumed at the next start ends
    300 deg from where it began, not 300 deg more."""
    stack = Stack(tmp_path)
    try:
        url, pose = stack.emulator(
            free_port(), "kitchen", extra=["--rot-vel-max", "200", "--rot-accel", "400"]
        )
        s = _settings(tmp_path, camera={"url": f"sim://?pose_file={pose}"}, base={"url": url})
        state, turned, _ = _rotate_300_shut_down_and_resumed(s, url)
    finally:
        stack.close()
    assert ("succeeded", -60) == (state, round(turned / 5) * 5)


def _rotate_300_shut_down_and_resumed(s: Settings, url: str) -> tuple[str, float, float]:
    """A rotate 300 on the base at `url`, shut down (SIGTERM's) once its odometry has
    turned 100 deg, and resumed by a robotd started again: the job's state and how far the
    odometry and (on the sim base) the truth turned in all, wrapped; the truth 0 where the
    base does not tell it."""
    rp = InProcess(s, url)
    try:
        base = rp.daemon.base
        h0 = base.status().pose.heading_deg
        t0 = base.true_pose().heading_deg if hasattr(base, "true_pose") else 0.0
        job = rp.store.enqueue("rotate", {"angle_deg": 300.0})
        t = threading.Thread(target=rp.daemon.run_once)
        t.start()
        deadline = time.monotonic() + 20
        while wrap_deg(base.status().pose.heading_deg - h0) < 100:
            assert time.monotonic() < deadline
            time.sleep(0.005)
        rp.daemon.shutdown("signal SIGTERM")
        t.join(5)
    finally:
        rp.close()
    again = InProcess(s, url)
    try:
        again.daemon.run_once()
        base = again.daemon.base
        end = base.status().pose.heading_deg
        true_end = base.true_pose().heading_deg if hasattr(base, "true_pose") else 0.0
        state = again.store.get(job.id).state
    finally:
        again.close()
    return state, wrap_deg(end - h0), wrap_deg(true_end - t0)


def test_on_the_sim_base_with_state_a_rotate_resumed_after_a_shutdown_turns_what_was_left(
    tmp_path: Path,
) -> None:
    """The sim base's `state=` keeps the robot where it was across robotd's restart (its
    odometry counting on, as ARCOS firmware's does): a rotate 300 stopped by SIGTERM's
    shutdown after about 100 deg ends 300 deg from where it began, truly too."""
    kept = tmp_path / "robot.json"  # no drift: the truth turns as the odometry says
    url = (
        "sim://?world=demo&place=kitchen&speed=8&heading=0&rot_sd_deg=0&rot_bias_deg=0"
        f"&state={kept}"
    )
    state, turned, truly = _rotate_300_shut_down_and_resumed(_settings(tmp_path), url)
    assert ("succeeded", -60, -60) == (state, round(turned / 5) * 5, round(truly / 5) * 5)


def test_a_rotate_made_before_its_result_was_recorded_is_not_turned_again(s: Settings) -> None:
    """A rotate that turned and was killed before its end was written succeeds at the next
    start without turning the robot again."""
    job_id, _ = _killed_before_finish(s, "rotate", angle_deg=90.0)
    again = InProcess(s, KITCHEN)
    try:
        h0 = again.daemon.base.status().pose.heading_deg
        again.daemon.run_once()
        moved = again.daemon.base.status().pose.heading_deg - h0
        state = again.store.get(job_id).state
    finally:
        again.close()
    assert ("succeeded", 0) == (state, round(moved))


def _turning(rp: InProcess) -> tuple[Job, threading.Thread]:
    """A rotate 300 queued and run in a thread, returned once the robot turns."""
    job = rp.store.enqueue("rotate", {"angle_deg": 300.0})
    t = threading.Thread(target=rp.daemon.run_once)
    t.start()
    deadline = time.monotonic() + 20
    while not rp.daemon.base.status().moving:
        assert time.monotonic() < deadline
        time.sleep(0.005)
    return job, t


def test_a_stop_followed_by_a_shutdown_cancels_the_job(s: Settings) -> None:
    """`robotctl stop` and then SIGTERM while the stopped turn ends: the job is cancelled,
    not left interrupted to move the robot again at the next start."""
    rp = InProcess(s, KITCHEN)
    try:
        job, t = _turning(rp)
        rp.daemon.handle({"cmd": "stop"})
        rp.daemon.shutdown("signal SIGTERM")
        t.join(5)
        state = rp.store.get(job.id).state
    finally:
        rp.close()
    assert "cancelled" == state


def test_with_on_interrupted_fail_a_job_a_shutdown_interrupted_is_failed_at_the_next_start(
    tmp_path: Path,
) -> None:
    """jobs.on_interrupted = fail covers a job robotd's shutdown (SIGTERM: systemctl stop or a
    reboot) left interrupted, as it does one a crash left running: failed at the next
    start, saying so, and the robot does not turn again."""
    s = _settings(tmp_path, jobs={"on_interrupted": "fail"})
    rp = InProcess(s, KITCHEN)
    try:
        job, t = _turning(rp)
        rp.daemon.shutdown("signal SIGTERM")
        t.join(5)
        left = rp.store.get(job.id).state
    finally:
        rp.close()
    again = InProcess(s, KITCHEN)
    try:
        h0 = again.daemon.base.status().pose.heading_deg
        again.daemon.run_once()
        moved = again.daemon.base.status().pose.heading_deg - h0
        got = again.store.get(job.id)
    finally:
        again.close()
    assert ("interrupted", "failed", 0) == (left, got.state, round(moved))
    assert "interrupted by robotd's shutdown or a reboot mid-turn (jobs.on_interrupted = fail)" == (
        got.error
    )


def test_with_on_interrupted_fail_a_sweep_waiting_for_its_worker_is_failed_and_unspooled(
    tmp_path: Path,
) -> None:
    """A sweep left interrupted while it waited for its worker, robotd then restarted with
    on_interrupted = fail: failed, and its spooled frames removed."""
    s = _settings(tmp_path)
    job_id = _interrupted_sweep(s)
    failing = _settings(tmp_path, jobs={"on_interrupted": "fail"})
    rp = InProcess(failing, KITCHEN)
    try:
        got = rp.store.get(job_id)
    finally:
        rp.close()
    assert ("failed", []) == (got.state, Spool(failing.spool_dir).folders())
    assert re.fullmatch(
        r"interrupted by robotd's shutdown or a reboot after \d+ frames sent "
        r"\(jobs.on_interrupted = fail\)",
        got.error or "",
    )


# --- a learn's end ---------------------------------------------------------------------------
def test_a_learn_killed_after_its_final_answer_is_resumed_to_its_stored_visit(
    tmp_path: Path,
) -> None:
    """A learn whose final answer came but whose result was not written (robotd killed in
    between) still has its spool (robotd's client keeps it until the result is recorded):
    the next start replays it, the worker answers with the visit it stored (its final
    again), and the job succeeds with nothing taught twice and no spool left."""
    stack = Stack(tmp_path)
    try:
        endpoint = stack.worker(tmp_path / "places.sqlite", free_port(), insecure=True)
        s = _settings(tmp_path, endpoint, worker={"reply_timeout_s": 5.0, "retries": 2})
        job_id, _ = _killed_before_finish(s, "learn", place="kitchen", visit="A", frames=2)
        got = _resume(s, job_id)
    finally:
        stack.close()
    stored = (got.result or {}).get("stored") or {}
    assert ("succeeded", ("kitchen", "A", 2), []) == (
        got.state,
        (stored.get("place"), stored.get("visit"), stored.get("sets")),
        sorted(p.name for p in s.spool_dir.iterdir()) if s.spool_dir.exists() else [],
    ), (got.error, stored)


def test_an_early_stopped_sweep_killed_in_its_end_only_ends_when_resumed(
    tmp_path: Path,
) -> None:
    """A localise that stopped early and was killed while ending (its final come, its
    result not written) takes no more frames and turns no more when resumed: it only ends,
    with the frames and the early stop it had."""
    stack = Stack(tmp_path)
    try:
        endpoint = stack.worker(tmp_path / "places.sqlite", free_port(), insecure=True)
        s = _settings(tmp_path, endpoint, worker={"reply_timeout_s": 5.0, "retries": 2})
        # two places: against one alone nothing is told with confidence (vision.decide)
        for url, place in ((OFFICE, "office"), (KITCHEN, "kitchen")):
            taught = InProcess(s, url)
            try:
                taught.run("learn", place=place, visit="A")
            finally:
                taught.close()
        job_id, first = _killed_before_finish(s, "localise")  # the sweep killed while ending
        rp = InProcess(s, KITCHEN)
        try:
            heading = rp.daemon.base.status().pose.heading_deg
            rp.daemon.run_once()
            got = rp.store.get(job_id)
            turned = abs(wrap_deg(rp.daemon.base.status().pose.heading_deg - heading))
        finally:
            rp.close()
    finally:
        stack.close()
    assert first["stopped_early"] and first["frames"] < 36, first
    assert ("succeeded", first["frames"], True) == (
        got.state,
        (got.result or {}).get("frames"),
        (got.result or {}).get("stopped_early"),
    ), got.error
    assert turned < 1.0


def test_a_sweep_killed_while_its_spool_was_removed_says_the_result_was_lost(
    s: Settings,
) -> None:
    """A sweep killed during its end while its spool was being removed (sweep.json gone
    first, a frame left) fails saying its result was lost, not that it has no spool."""
    job_id, sweep_id = _crashed_sweep(s)
    store = JobStore(s.jobs_db)
    store.set_progress(job_id, {**store.get(job_id).progress, "frames_sent": 2, "ending": True})
    store.close()
    (s.spool_dir / sweep_id / "sweep.json").unlink()
    (s.spool_dir / sweep_id / "000000.frame").unlink()
    got = _resume(s, job_id)
    assert ("failed", True) == (got.state, "the result is lost" in (got.error or "")), got.error


# --- a damaged spool -------------------------------------------------------------------------
def test_a_resumed_sweep_whose_sweep_json_is_empty_fails_naming_it(s: Settings) -> None:
    """A crashed sweep whose spooled sweep.json is zero bytes fails at resume with the file
    named, not an internal error."""
    job_id, sweep_id = _crashed_sweep(s)
    (s.spool_dir / sweep_id / "sweep.json").write_bytes(b"")
    got = _resume(s, job_id)
    assert ("failed", True) == (
        got.state,
        f"spooled sweep {sweep_id} is damaged: {s.spool_dir / sweep_id / 'sweep.json'}: not JSON"
        in (got.error or ""),
    ), got.error


def test_a_resumed_sweep_with_a_torn_frame_fails_naming_it(s: Settings) -> None:
    """A crashed sweep whose last spooled frame was torn (cut short) fails at resume naming
    the frame, before anything of it is sent."""
    job_id, sweep_id = _crashed_sweep(s)
    path = s.spool_dir / sweep_id / "000001.frame"
    path.write_bytes(path.read_bytes()[:-2])
    got = _resume(s, job_id)
    assert ("failed", True) == (
        got.state,
        f"damaged: {path}: image of 2 bytes" in (got.error or ""),
    )


def test_a_foreign_file_named_like_a_frame_fails_the_sweep_naming_it(s: Settings) -> None:
    """A file `2.frame` put beside frames 0 and 1 of a crashed sweep fails that job by
    name, not as an internal error."""
    job_id, sweep_id = _crashed_sweep(s)
    (s.spool_dir / sweep_id / "2.frame").write_bytes(b"x")
    got = _resume(s, job_id)
    assert "not a frame's name" in (got.error or ""), got.error


def test_a_damaged_sweep_fails_and_the_next_job_runs(s: Settings) -> None:
    """A damaged spooled sweep fails its job only: robotd goes on to the next one."""
    job_id, sweep_id = _crashed_sweep(s)
    (s.spool_dir / sweep_id / "000000.frame").write_bytes(b"")
    store = JobStore(s.jobs_db)
    nxt = store.enqueue("rotate", {"angle_deg": 10.0})
    store.close()
    rp = InProcess(s, KITCHEN)
    try:
        rp.daemon.run_once()
        rp.daemon.run_once()
        states = (rp.store.get(job_id).state, rp.store.get(nxt.id).state)
    finally:
        rp.close()
    assert ("failed", "succeeded") == states


# --- a full disk -----------------------------------------------------------------------------
def _full_disk_at(path: Path) -> None:
    """The temporary file the spool writes `path` through is /dev/full (ENOSPC on write)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    os.symlink("/dev/full", path.with_name(f".{path.name}.tmp"))


def test_a_frame_spooled_on_a_full_disk_holds_the_job_to_resume_saying_so(s: Settings) -> None:
    """A sweep whose first frame meets a full disk is held (interrupted, its spool folder
    kept) with `the disk is full` and that robotd resumes it, not failed or an internal
    error; robotd goes on (tests/robotd/test_disk_full.py fills a real disk)."""
    store = JobStore(s.jobs_db)
    job = store.enqueue("localise")
    store.close()
    _full_disk_at(s.spool_dir / job.params["sweep_id"] / "000000.frame")
    rp = InProcess(s, KITCHEN)
    try:
        rp.daemon.run_once()
        got = rp.store.get(job.id)
    finally:
        rp.close()
    error = got.error or ""
    assert ("interrupted", True, [job.params["sweep_id"]]) == (
        got.state,
        "(the disk is full)" in error and "resumes it by itself once there is room" in error,
        Spool(s.spool_dir).folders(),
    ), error


def test_a_write_to_a_full_disk_leaves_no_temporary_file(tmp_path: Path) -> None:
    """The spool's write that meets a full disk removes its half-written temporary file."""
    from offload.protocol import Frame
    from robotd.errors import OffloadError

    sp = Spool(tmp_path)
    sp.open_sweep("s1", "localise", None, None)
    _full_disk_at(tmp_path / "s1" / "000000.frame")
    f = Frame(sweep_id="s1", seq=0, mode="localise", heading_deg=0.0, width=2, height=2, nbytes=4)
    with pytest.raises(OffloadError, match="disk is full"):
        sp.put(f, b"abcd")
    assert ["sweep.json"] == sorted(os.listdir(tmp_path / "s1"))


def test_a_rotate_whose_robotd_was_killed_mid_turn_ends_where_it_was_asked(
    tmp_path: Path,
) -> None:
    """robotd SIGKILLed midway through a rotate 270 on the ARCOS emulator and restarted: the
    job resumes and the robot ends 270 deg from where it began, not turned 270 deg again."""
    from robotd.stack import request, wait_for, wait_job

    stack = Stack(tmp_path)
    try:
        url, pose = stack.emulator(
            free_port(), "kitchen", extra=["--rot-vel-max", "150", "--rot-accel", "400"]
        )
        cfg = stack.robotd_config(
            "robotd", url, f"sim://?pose_file={pose}", "tcp://127.0.0.1:1", insecure=True
        )
        sock = stack.robotd(cfg)

        def heading() -> float:
            return float(request(sock, {"cmd": "status"})["base"]["heading_deg"])

        h0 = heading()
        job = request(sock, {"cmd": "rotate", "angle_deg": 270.0})["job"]
        wait_for(lambda: wrap_deg(heading() - h0) > 90, 20.0, "a third of the turn")
        stack.kill("robotd")
        sock = stack.robotd(cfg)
        done = wait_job(sock, job["id"], 20.0)
        wait_for(lambda: not request(sock, {"cmd": "status"})["base"]["moving"], 10.0, "still")
        end = heading()
    finally:
        stack.close()
    assert ("succeeded", 1, -90) == (
        done["state"],
        done["interruptions"],
        round(wrap_deg(end - h0) / 5) * 5,
    )


def test_a_job_that_crashes_robotd_on_every_try_is_failed_not_resumed_for_ever(
    s: Settings,
) -> None:
    """A job robotd dies running on each of its jobs.max_attempts (3) tries is failed at
    the next start with the reason, so robotd does not crash-loop on it under systemd."""
    store = JobStore(s.jobs_db)
    job = store.enqueue("rotate", {"angle_deg": 10.0})
    store.close()
    for _ in range(3):
        rp = InProcess(s, KITCHEN)  # start: recovery
        rp.store.claim_next()  # the job starts; robotd dies (nothing more is written)
        rp.close()
    rp = InProcess(s, KITCHEN)
    try:
        got = rp.store.get(job.id)
    finally:
        rp.close()
    assert ("failed", True) == (got.state, "on its last of 3 tries" in (got.error or ""))


# --- a rollback: jobs a newer robotd left -----------------------------------------------------
def test_a_sweep_a_newer_robotd_left_interrupted_with_a_key_this_one_lacks_is_failed_unturned(
    s: Settings,
) -> None:
    """After a rollback, an interrupted sweep whose params hold a key this robotd does not
    know is failed at its start naming the key, its spooled frames dropped, the robot not
    turned: resumed, it would be taken otherwise than asked, without a word."""
    import json
    import sqlite3

    job_id, sweep_id = _crashed_sweep(s)
    with sqlite3.connect(s.jobs_db) as db:  # as a newer robotd, with a new key, queued it
        db.execute(
            "UPDATE jobs SET params = ? WHERE id = ?",
            (json.dumps({"sweep_id": sweep_id, "full": True, "spiral_deg": 30}), job_id),
        )
    db.close()
    rp = InProcess(s, KITCHEN)
    try:
        h0 = rp.daemon.base.status().pose.heading_deg
        ran = rp.daemon.run_once()
        moved = abs(wrap_deg(rp.daemon.base.status().pose.heading_deg - h0))
        got = rp.store.get(job_id)
    finally:
        rp.close()
    assert ("failed", False, 0, []) == (got.state, ran, round(moved), Spool(s.spool_dir).folders())
    assert (got.error or "").startswith(
        "not run: its params hold spiral_deg, which this robotd's localise does not know"
    )


def test_every_job_robotds_requests_make_is_still_run_after_a_restart(s: Settings) -> None:
    """The params robotd's own requests give a job (every sweep option, a learn, a
    rotate) are all known to it: a restart fails none of them."""
    rp = InProcess(s, KITCHEN)
    try:
        for req in (
            {"cmd": "sweep", "full": True, "frames": 6, "step_deg": 10, "coarse_deg": 30,
             "stop_on": "area"},
            {"cmd": "sweep", "place": "kitchen", "visit": "B", "frames": 3, "step_deg": 10},
            {"cmd": "rotate", "angle_deg": 10},
        ):  # fmt: skip
            rp.daemon.handle(req)
    finally:
        rp.close()
    again = InProcess(s, KITCHEN)
    try:
        states = [j.state for j in again.store.list()]
    finally:
        again.close()
    assert ["queued"] * 3 == states
