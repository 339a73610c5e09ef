"""End to end: robotd (real process or the real Daemon in-process), a real offload worker
(CURVE), the sim HAL or the ARCOS emulator, robotctl. The worker knows visit A of every demo
place; queries are put down elsewhere (another visit's spot, a random heading)."""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from robotd.inprocess import InProcess, settings_for, sim_url
from robotd.settings import load_settings
from robotd.stack import Stack, free_port, request, wait_for, wait_job

pytestmark = pytest.mark.timeout(240)


def _robotctl(sock: Path, *args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "robotd.robotctl", *args, "--socket", str(sock)],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def _lines(out: str) -> list[dict[str, Any]]:
    return [json.loads(line) for line in out.splitlines() if line.strip()]


def _true_pose(pose_file: Path) -> dict[str, Any]:
    for _ in range(50):
        try:
            return json.loads(pose_file.read_text())  # type: ignore[no-any-return]
        except (OSError, ValueError):
            time.sleep(0.01)
    raise AssertionError(f"cannot read {pose_file}")


def test_sim_sweep_through_robotd_finds_the_place(
    stack: Stack, taught: tuple[Stack, str], world: Any
) -> None:
    """robotd on the sim HAL, driven by robotctl sweep --json, names the right place."""
    base = sim_url(world, "bedroom", "B", 123.0, seed=5)
    cfg = stack.robotd_config(
        "robotd", base, "sim://?robot=sim", taught[1], sweep={"settle_s": 0.0}
    )
    sock = stack.robotd(cfg)
    out = _robotctl(sock, "sweep", "--json")
    final = _lines(out.stdout)[-1]["job"]["result"]["decision"]
    assert ("bedroom", 0) == (final["best_place"], out.returncode)
    # a confident answer of default's rule says how well its matches agreed, and over
    # how wide a view
    assert "confident" == final["status"]
    assert final["agreement"] >= 0.6 and 0 <= final["view_deg"] <= 360


def test_arcos_sweep_through_robotd_finds_the_place(
    stack: Stack, taught: tuple[Stack, str], world: Any
) -> None:
    """The same through the ARCOS emulator (real ARCOS bytes over TCP)."""
    kitchen = world.place("kitchen")
    c, ref = kitchen.panorama("C"), kitchen.panoramas[0]
    url, pose = stack.emulator(
        free_port(),
        "kitchen",
        c.x_m - ref.x_m,
        c.y_m - ref.y_m,
        211.0,
        extra=["--rot-vel-max", "200", "--rot-accel", "400"],
    )
    cfg = stack.robotd_config(
        "robotd", url, f"sim://?pose_file={pose}", taught[1], sweep={"settle_s": 0.1}
    )
    sock = stack.robotd(cfg)
    out = _robotctl(sock, "sweep", "--json")
    decisions = [e for e in _lines(out.stdout) if e.get("event") == "decision"]
    assert ("kitchen", True) == (decisions[-1]["best_place"], len(decisions) > 0)


def test_early_stop_saves_frames_and_is_never_wrong(
    tmp_path: Path, taught: tuple[Stack, str], world: Any
) -> None:
    """On the demo world, early-stopped sweeps take fewer than 36 frames and none stops on a
    wrong place (every place, put down at visit B's and C's spots at random headings)."""
    stack = Stack(tmp_path)
    (tmp_path / "keys").symlink_to(taught[0].root / "keys")
    s = settings_for(stack, "es", taught[1], sweep={"settle_s": 0.0})
    rng = random.Random(11)
    rp = InProcess(s, sim_url(world, "kitchen", "B", 0.0))
    outcomes = []
    try:
        for place in world.places:
            for pano in ("B", "C"):
                start, seed = rng.uniform(0, 360), rng.randrange(10_000)
                rp.put_down(sim_url(world, place.id, pano, start, seed=seed))
                r = rp.run("localise").result
                outcomes.append(
                    (place.id, r["decision"]["best_place"], r["frames"], r["stopped_early"])
                )
    finally:
        rp.close()
    wrong_early = [o for o in outcomes if o[3] and o[0] != o[1]]
    frames = sum(o[2] for o in outcomes)
    assert ([], True) == (wrong_early, frames < 36 * len(outcomes)), outcomes


def test_sigkill_mid_sweep_resumes_with_no_frame_lost(
    stack: Stack, taught: tuple[Stack, str], world: Any
) -> None:
    """robotd SIGKILLed mid-sweep and restarted resumes the job and finishes every frame."""
    lab = world.place("lab")
    b, ref = lab.panorama("B"), lab.panoramas[0]
    url, _pose = stack.emulator(
        free_port(),
        "lab",
        b.x_m - ref.x_m,
        b.y_m - ref.y_m,
        77.0,
        extra=["--rot-vel-max", "200", "--rot-accel", "400"],
    )
    cfg = stack.robotd_config(
        "robotd", url, "sim://?pose_file=" + str(_pose), taught[1], sweep={"settle_s": 0.05}
    )
    sock = stack.robotd(cfg)
    job = request(sock, {"cmd": "sweep", "full": True, "frames": 20})["job"]

    def sent() -> int:
        return int(
            request(sock, {"cmd": "job", "id": job["id"]})["job"]["progress"].get("frames_sent", 0)
        )

    wait_for(lambda: sent() >= 8, 120.0, "8 frames")
    stack.kill("robotd")
    sock = stack.robotd(cfg)
    done = wait_job(sock, job["id"], 150.0)
    r = done["result"]
    assert ("succeeded", 20, 20, True, 1) == (
        done["state"],
        r["frames"],
        r["decision"]["frame_count"],
        r["resumed"],
        done["interruptions"],
    )


def test_stop_halts_a_running_sweep_within_half_a_second(
    stack: Stack, taught: tuple[Stack, str]
) -> None:
    """A stop mid-turn: the emulated robot's true heading is still within 0.5 s of robotd
    being asked (over its control socket: robotctl's own start-up, 0.3-0.6 s of Python on
    a loaded machine, is not robotd's to answer for; robotctl stop is tested elsewhere)."""
    url, pose = stack.emulator(
        free_port(), "hallway", 0.0, 0.0, 10.0, extra=["--rot-vel-max", "40", "--rot-accel", "400"]
    )
    cfg = stack.robotd_config(
        "robotd", url, f"sim://?pose_file={pose}", taught[1], sweep={"settle_s": 0.0}
    )
    sock = stack.robotd(cfg)
    job = request(sock, {"cmd": "sweep", "full": True})["job"]
    wait_for(lambda: _true_pose(pose)["moving"], 60.0, "the robot turning", interval_s=0.005)
    t0 = time.monotonic()
    out = request(sock, {"cmd": "stop"})
    wait_for(lambda: not _true_pose(pose)["moving"], 5.0, "the robot still", interval_s=0.005)
    halted_s = time.monotonic() - t0
    h1 = _true_pose(pose)["heading_deg"]
    time.sleep(1.0)  # nothing may start it again
    h2 = _true_pose(pose)["heading_deg"]
    state = wait_job(sock, job["id"], 10.0)["state"]
    assert (True, True, "cancelled", True) == (
        out["ok"],
        halted_s < 0.5,
        state,
        abs(h2 - h1) < 0.2,
    ), halted_s


def test_lost_worker_costs_no_frames(tmp_path: Path) -> None:
    """The worker dies mid-sweep and comes back: the job waits, resumes from the spool and
    ends with every frame."""
    stack = Stack(tmp_path)
    try:
        _lost_worker(stack)
    finally:
        stack.close()


def _lost_worker(stack: Stack) -> None:
    port = free_port()
    db = stack.root / "empty.sqlite"
    endpoint = stack.worker(db, port, name="w")
    cfg = stack.robotd_config(
        "robotd",
        "sim://?world=demo&place=office&speed=8",
        "sim://?robot=sim",
        endpoint,
        sweep={"settle_s": 0.1},
        worker={"reply_timeout_s": 1.0, "retries": 1},
        jobs={"retry_after_s": 0.5, "max_attempts": 10},
    )
    sock = stack.robotd(cfg)
    # A learn sweep: the worker's database starts empty, and learning needs every frame.
    job = request(sock, {"cmd": "sweep", "place": "office", "visit": "T", "frames": 12})["job"]

    def sent() -> int:
        return int(
            request(sock, {"cmd": "job", "id": job["id"]})["job"]["progress"].get("frames_sent", 0)
        )

    wait_for(lambda: sent() >= 4, 60.0, "4 frames")
    stack.kill("w")
    wait_for(
        lambda: request(sock, {"cmd": "job", "id": job["id"]})["job"]["state"] == "interrupted",
        30.0,
        "the job to wait for the worker",
    )
    stack.worker(db, port, name="w")
    done = wait_job(sock, job["id"], 90.0)
    frames = [e for e in _lines(stack.log_text("robotd")) if e.get("event") == "frame"]
    assert ("succeeded", 12, 12, True) == (
        done["state"],
        done["result"]["frames"],
        done["result"]["stored"]["sets"],
        done["interruptions"] >= 1,
    ), frames


def test_a_sweep_told_to_stop_on_the_area_stops_once_sure_of_it(
    tmp_path: Path, taught: tuple[Stack, str], world: Any
) -> None:
    """Where places share an open-plan area (declared with `offload db area`), `robotctl
    sweep --stop-on area` stops at the first frame sure of the area (or of the place), names
    the area, and exits 0: put down in the kitchen, whose look-alikes are the lab and the
    living room, it is sure of an area of the three long before it is of the kitchen."""
    import re
    import sqlite3

    db = tmp_path / "areas.sqlite"
    with sqlite3.connect(taught[0].root / "places.sqlite") as src, sqlite3.connect(db) as dst:
        src.backup(dst)
    cli = [sys.executable, "-m", "offload.cli", "db", "area", "kitchen", "lab", "living"]
    subprocess.run([*cli, "--area", "open-plan", "--db", str(db)], check=True, timeout=60)
    stack = Stack(tmp_path)
    (tmp_path / "keys").symlink_to(taught[0].root / "keys")
    try:
        endpoint = stack.worker(db, free_port())
        base = re.sub(r"seed=\d+", "seed=5", sim_url(world, "kitchen", "B", 40.0))
        cfg = stack.robotd_config(
            "robotd", base, "sim://?robot=sim", endpoint, sweep={"settle_s": 0.0}
        )
        sock = stack.robotd(cfg)
        out = _robotctl(sock, "sweep", "--stop-on", "area", "--json")
    finally:
        stack.close()
    lines = _lines(out.stdout)
    res = lines[-1]["job"]["result"]
    sure = [
        e["frame_count"]
        for e in lines
        if e.get("event") == "decision" and e["frame_count"] >= 3 and (e["area_safe"] or e["safe"])
    ]
    assert (0, True, "area", "open-plan", True) == (
        out.returncode,
        res["stopped_early"],
        res["stop_on"],
        res["decision"]["area"],
        res["decision"]["area_safe"],
    ), out.stdout[-2000:]
    # stopped on the area, the kitchen itself not yet sure (measured: after 3 frames, its
    # look-alikes at 0.52-0.56 of its score, the best place outside the area at 0.22-0.29)
    assert (sure[0], False) == (res["frames"], res["decision"]["safe"])


def test_a_sweep_that_looks_round_coarse_first_names_the_place(
    tmp_path: Path, taught: tuple[Stack, str], world: Any
) -> None:
    """`sweep --coarse 30` (robotd.order) takes its frames at 0, 30, ... 330 from where it
    was put down, then 10, 40, ... 340, then 20, 50, ... 350, each turned to from the
    odometry, and the worker names the place from frames in that order."""
    import re

    stack = Stack(tmp_path)
    (tmp_path / "keys").symlink_to(taught[0].root / "keys")
    s = settings_for(stack, "coarse", taught[1], sweep={"settle_s": 0.0})
    url = re.sub(r"seed=\d+", "seed=5", sim_url(world, "office", "B", 75.0))
    rp = InProcess(s, url)
    events = rp.bus.subscribe()
    try:
        job = rp.run("localise", full=True, coarse_deg=30)
    finally:
        rp.close()
    assert job.state == "succeeded", job.error
    assert (36, "office") == (job.result["frames"], job.result["decision"]["best_place"])
    headings = []
    while not events.empty():
        e = events.get()
        if e.get("event") == "frame":
            headings.append(e["heading_deg"])
    want = [0, 30, 60, 90, 120, 150, 180, 210, 240, 270, 300, 330, 10, 40]
    assert all(abs((h - w + 180) % 360 - 180) < 1.0 for h, w in zip(headings, want, strict=False))
    assert 36 == len(headings)


FAST = ["--rot-vel-max", "200", "--rot-accel", "400"]  # the emulator's robot turns briskly


def _lab_sweep_on_the_emulator(
    stack: Stack, endpoint: str, world: Any, frames: int = 12
) -> tuple[int, Path, Path, Path, dict[str, Any]]:
    """The ARCOS emulator at lab's B spot over TCP, robotd on it, and a localise of the
    whole turn in `frames` frames queued: (port, true-pose file, robotd's config, its
    socket, the job)."""
    lab = world.place("lab")
    b, ref = lab.panorama("B"), lab.panoramas[0]
    port = free_port()
    url, pose = stack.emulator(port, "lab", b.x_m - ref.x_m, b.y_m - ref.y_m, 77.0, extra=FAST)
    cfg = stack.robotd_config(
        "robotd", url, f"sim://?pose_file={pose}", endpoint, sweep={"settle_s": 0.05}
    )
    sock = stack.robotd(cfg)
    whole_turn = {"full": True, "frames": frames, "step_deg": 360.0 / frames}
    job = request(sock, {"cmd": "sweep", **whole_turn})["job"]
    return port, pose, cfg, sock, job


def _frames_sent(sock: Path, job_id: int, n: int) -> None:
    """Wait until job `job_id` has sent `n` frames."""

    def sent() -> int:
        job = request(sock, {"cmd": "job", "id": job_id})["job"]
        return int(job["progress"].get("frames_sent", 0))

    wait_for(lambda: sent() >= n, 60.0, f"{n} frames")


def test_lost_base_link_starts_the_sweep_again(
    stack: Stack, taught: tuple[Stack, str], world: Any
) -> None:
    """The ARCOS emulator killed mid-sweep and started again where the robot stands, its
    odometry back at zero as a controller reset's (or AMRISim's new session's): the sweep
    waits for the link, starts again from its first frame under a new id, and ends with
    every frame of one sweep. `robotctl wait` follows it through and `jobs` says so."""
    # 24 frames: at 12, 30 deg apart, lab was now and then named without confidence
    port, pose, _cfg, sock, job = _lab_sweep_on_the_emulator(stack, taught[1], world, 24)
    wait = ["wait", str(job["id"]), "--json", "--socket", str(sock)]
    follow = subprocess.Popen(
        [sys.executable, "-m", "robotd.robotctl", *wait],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        _frames_sent(sock, job["id"], 3)
        stack.kill("emulator")
        true = _true_pose(pose)
        # the robot stands where it was; its controller counts from zero again
        stack.emulator(port, "lab", true["x_m"], true["y_m"], true["heading_deg"], extra=FAST)
        out, _ = follow.communicate(timeout=120)
    finally:
        follow.kill()
    events = _lines(out)
    job = events[-1]["job"]
    r = job["result"]
    kinds = [e.get("event") for e in events]
    # the place named from the frames of one whole sweep, none of those before the loss
    assert (0, "succeeded", 24, 24, "lab", 1, r["sweep_id"]) == (
        follow.returncode,
        job["state"],
        r["frames"],
        r["decision"]["frame_count"],
        r["decision"]["best_place"],
        r["link_restarts"],
        f"{job['params']['sweep_id']}-1",
    ), events[-1]
    assert {"base_link_lost", "sweep_restarted"} <= set(kinds), kinds
    # neither sweep's frames are left spooled: the first went at the restart, the second
    # with the job's end
    assert [] == list((stack.root / "robotd-state" / "spool").iterdir())
    listed = subprocess.run(
        [sys.executable, "-m", "robotd.robotctl", "jobs", "--socket", str(sock)],
        capture_output=True,
        text=True,
        env={**os.environ, "COLUMNS": "200"},  # the state column whole on one line
    )
    assert "succeeded (restarted: base link lost)" in listed.stdout, listed.stdout


def test_robotd_killed_while_the_sweep_waits_for_the_base_link_starts_it_again(
    stack: Stack, taught: tuple[Stack, str], world: Any
) -> None:
    """robotd SIGKILLed while its sweep waits for a lost base link, the robot's controller
    back counting from zero: at the next start the sweep starts again from its first frame
    under a new id, not resumed from its spool across the two odometries."""
    port, pose, cfg, sock, job = _lab_sweep_on_the_emulator(stack, taught[1], world)
    _frames_sent(sock, job["id"], 3)
    stack.kill("emulator")
    wait_for(lambda: "base_link_wait" in stack.log_text("robotd"), 20.0, "the wait")
    stack.kill("robotd")
    true = _true_pose(pose)
    stack.emulator(port, "lab", true["x_m"], true["y_m"], true["heading_deg"], extra=FAST)
    sock = stack.robotd(cfg)
    done = wait_job(sock, job["id"], 120.0)
    r = done["result"]
    assert ("succeeded", 12, 1, f"{job['params']['sweep_id']}-1") == (
        done["state"],
        r["frames"],
        r.get("link_restarts"),
        r["sweep_id"],
    ), done
    # the spool goes just after the job is recorded done (kept until then: a crash before
    # resumes it), so a loaded machine may list it for a moment
    spool = stack.root / "robotd-state" / "spool"
    wait_for(lambda: not list(spool.iterdir()), 10.0, "the spool emptied")


@pytest.mark.parametrize(
    ("base", "said", "waited"),
    [
        ({"link_wait_s": 1.0}, "; it did not come back within 1 s (base.link_wait_s)", True),
        (
            {"link_restarts": 0},
            "; the sweep has started again 0 times for a lost base link, as often as "
            "base.link_restarts allows",
            False,
        ),
        ({"link_wait_s": 0.0}, "; the sweep does not wait for it (base.link_wait_s = 0)", False),
    ],
)
def test_base_link_that_stays_down_fails_the_sweep_named(
    stack: Stack, taught: tuple[Stack, str], base: dict[str, Any], said: str, waited: bool
) -> None:
    """With the robot gone for good, the sweep fails after base.link_wait_s; with no
    restart left, or link_wait_s = 0, at once, and robotctl is not told that it waits.
    The error says which setting ended it."""
    url, pose = stack.emulator(free_port(), "hallway", 0.0, 0.0, 10.0)
    cfg = stack.robotd_config(
        "robotd",
        url,
        f"sim://?pose_file={pose}",
        taught[1],
        sweep={"settle_s": 0.05},
        base={"url": url, **base},
    )
    sock = stack.robotd(cfg)
    job = request(sock, {"cmd": "sweep", "full": True, "frames": 12})["job"]
    wait_for(
        lambda: (
            request(sock, {"cmd": "job", "id": job["id"]})["job"]["progress"].get("frames_sent", 0)
            >= 2
        ),
        60.0,
        "2 frames",
    )
    stack.kill("emulator")
    done = wait_job(sock, job["id"], 30.0)
    assert ("failed", True, waited) == (
        done["state"],
        done["error"].endswith(said),
        "base_link_wait" in stack.log_text("robotd"),
    ), done


def test_a_camera_that_drops_out_is_waited_for_with_the_robot_still(
    stack: Stack, taught: tuple[Stack, str], world: Any
) -> None:
    """The sim camera gives no frame for 3 s after its 4th (a USB camera unplugged and
    back): the sweep waits with the robot still, takes every frame and names the place;
    robotctl says it waits for the camera. The base's turn errors seeded: with some (1974,
    one of 49 seeds tried) the whole turn's last frames leave lab's lead unsafe and the
    sweep ends unknown, as it should; the outage is what this test is about."""
    camera = "sim://?robot=sim&outage_after=4&outage_s=3"
    cfg = stack.robotd_config(
        "robotd",
        sim_url(world, "lab", "B", 77.0, seed=5),
        camera,
        taught[1],
        sweep={"settle_s": 0.0},
    )
    sock = stack.robotd(cfg)
    # the whole turn in 12 frames 30 deg apart
    request(sock, {"cmd": "sweep", "full": True, "frames": 12, "step_deg": 30.0})
    wait = [sys.executable, "-m", "robotd.robotctl", "wait", "1", "--socket", str(sock)]
    follow = subprocess.Popen(wait, stdout=subprocess.PIPE, text=True)
    try:
        wait_for(
            lambda: request(sock, {"cmd": "status"})["camera"].get("no_frame_s") is not None,
            30.0,
            "the outage",
        )
        status = _robotctl(sock, "status").stdout
        stdout, _ = follow.communicate(timeout=60)
    finally:
        follow.kill()
    done = request(sock, {"cmd": "job", "id": 1})["job"]
    text = " ".join(stdout.split())
    assert (0, "succeeded", 12, "lab") == (
        follow.returncode,
        done["state"],
        done["result"]["frames"],
        done["result"]["decision"]["best_place"],
    ), stdout
    assert "job 1: no frame from the camera (sim camera: no frame (an outage of 3 s" in text
    assert "the robot stands still and waits up to 30 s for it" in text
    assert f"camera: {camera} NO FRAME for " in status, status
    assert "s (the sweep waits up to 30 s for it, the robot still)" in status, status


def test_a_whole_turn_that_weakens_a_safe_lead_ends_unknown_and_says_so(
    stack: Stack, taught: tuple[Stack, str], world: Any
) -> None:
    """A full sweep's decision is the whole turn's. Put down at lab's B spot with the
    base's turn errors of seed 1974, lab is safe part-way and the last frames weaken its
    lead: the sweep ends unknown (robotctl exits 6), and robotctl and the job's result say
    that lab was safe after that many frames. (Another seed, or a change to the vision,
    may keep lab safe to the end: this test then needs a seed that does not.)"""
    cfg = stack.robotd_config(
        "robotd",
        sim_url(world, "lab", "B", 77.0, seed=1974),
        "sim://?robot=sim",
        taught[1],
        sweep={"settle_s": 0.0},
    )
    sock = stack.robotd(cfg)
    request(sock, {"cmd": "sweep", "full": True, "frames": 12, "step_deg": 30.0})
    out = _robotctl(sock, "wait", "1")
    res = request(sock, {"cmd": "job", "id": 1})["job"]["result"]
    was = res["safe_part_way"]
    assert (6, "unknown", "lab") == (out.returncode, res["decision"]["status"], was["best_place"])
    assert 2 <= was["frame_count"] < 12
    text = " ".join(out.stdout.split())
    assert f"lab was safe after {was['frame_count']} frames; the frames after weakened" in text


def _dark_after_2_frames(
    tmp_path: Path, world: Any, outage_s: float, **sections: dict[str, Any]
) -> InProcess:
    """robotd in-process at lab's B spot, its sim camera giving no frame for `outage_s`
    after its second, its worker endpoint one nobody listens on; `sections` besides."""
    cfg = Stack(tmp_path).robotd_config(
        "robotd",
        "sim://",
        f"sim://?robot=sim&outage_after=2&outage_s={outage_s}",
        f"tcp://127.0.0.1:{free_port()}",
        insecure=True,
        sweep={"settle_s": 0.0},
        **sections,
    )
    return InProcess(load_settings(cfg), sim_url(world, "lab", "B", 0.0))


def test_a_camera_gone_for_longer_than_camera_lost_wait_s_fails_the_sweep(
    tmp_path: Path, world: Any
) -> None:
    """No frame for longer than camera.lost_wait_s: the sweep fails, saying so."""
    rp = _dark_after_2_frames(tmp_path, world, 6.0, camera={"lost_wait_s": 1.0})
    try:
        job = rp.run("localise", full=True, frames=6)
    finally:
        rp.close()
    assert ("failed", True) == (
        job.state,
        job.error.endswith("no frame came within camera.lost_wait_s (1 s)"),
    ), job.error


def test_a_turn_asked_while_the_base_link_is_down_waits_for_it(stack: Stack) -> None:
    """`robotctl rotate 90` with the robot's controller gone (the emulator killed) and back
    1.5 s later: the turn waits for the link, then turns 90 deg from where the robot is."""
    port = free_port()
    url, pose = stack.emulator(port, "hallway", 0.0, 0.0, 10.0)
    cfg = stack.robotd_config("robotd", url, f"sim://?pose_file={pose}", "tcp://127.0.0.1:1")
    sock = stack.robotd(cfg)
    stack.kill("emulator")
    wait_for(lambda: request(sock, {"cmd": "status"})["base"]["link"] == "down", 10.0, "down")
    turn = subprocess.Popen(
        [sys.executable, "-m", "robotd.robotctl", "rotate", "90", "--socket", str(sock)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        time.sleep(1.5)
        stack.emulator(port, "hallway", 0.0, 0.0, 10.0)
        out, _ = turn.communicate(timeout=60)
    finally:
        turn.kill()
    text = " ".join(out.split())
    assert (0, True, True) == (
        turn.returncode,
        "job 1: the base link is down (" in text and "robotd waits up to 30 s for it" in text,
        text.endswith("heading 90.0 deg") or "turned 90" in text,
    ), out


def test_a_stop_while_the_sweep_waits_for_its_camera_ends_it_at_once(
    tmp_path: Path, world: Any
) -> None:
    """`stop` while the camera gives no frame ends the sweep within a second, not after the
    grab's timeout (5 s here): the wait tries in short grabs, checking between them."""
    rp = _dark_after_2_frames(
        tmp_path, world, 20.0, camera={"grab_timeout_s": 5.0}, worker={"reply_timeout_s": 30.0}
    )
    job = rp.store.enqueue("localise", {"full": True, "frames": 6})
    t = threading.Thread(target=rp.daemon.run_once)
    t.start()
    try:
        wait_for(lambda: rp.daemon.executor.camera_lost_since is not None, 30.0, "the wait")
        t0 = time.monotonic()
        rp.daemon.handle({"cmd": "stop"})
        t.join(10.0)
        ended_s = time.monotonic() - t0
        state = rp.store.get(job.id).state
    finally:
        rp.daemon.shutdown("test over")
        t.join(10.0)
        rp.close()
    assert ("cancelled", True) == (state, ended_s < 2.0), ended_s
