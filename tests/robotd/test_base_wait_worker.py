"""A sweep waiting for its base (the Pioneer's serial link gone, the ARCOS emulator on a pty
deaf and dumb for a while, as a pulled USB-serial cable) does not show its worker as not
answering. The worker answers the last frame sent before the link went while robotd waits
for the base; the offload client reads replies only when it is called, and a wait that
polled the base alone left the answer unread: status said `NO ANSWER from tcp://... for
9 s`, and a follower then `the worker answers again (after 10 s)`, though it had answered."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from hal.arcos import Cmd
from hal.arcos_emulator import ArcosEmulator, EmulatorOptions
from hal.kinematics import MotionLimits
from robotd.stack import Stack, free_port, request, wait_job
from robotd.status_view import worker_quiet

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[2]
UNPLUGGED_S = 6.0  # long enough that an unread answer would be 4 s late and said so


class Unplugged(ArcosEmulator):
    """The link goes dead for UNPLUGGED_S as the turn to the sweep's third frame begins:
    frame 1 sent, its answer coming while robotd waits for the base."""

    unplug_at = 2  # the second DHEAD: the turn to frame 2

    def __init__(self, opts: EmulatorOptions) -> None:
        super().__init__(opts)
        self.dheads = 0

    def _command(self, cmd: int, arg: int | str | None) -> None:
        super()._command(cmd, arg)
        if cmd == Cmd.DHEAD:
            self.dheads += 1
            if self.dheads == self.unplug_at:
                self.inject_disconnect(UNPLUGGED_S)


@dataclass
class Rig:
    stack: Stack
    emu: Unplugged
    sock: Path


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    """robotd on a Pioneer on a pty, its worker (an empty database, insecure) on 127.0.0.1."""
    pose = tmp_path / "pose.json"
    emu = Unplugged(
        EmulatorOptions(
            limits=MotionLimits(rot_vel_max_deg_s=200, rot_accel_deg_s2=600, rot_decel_deg_s2=600),
            sip_ms=50,
            world="demo",
            place="kitchen",
            pose_file=str(pose),
        )
    )
    stack = Stack(tmp_path)
    try:
        path = emu.start_pty()
        endpoint = stack.worker(tmp_path / "places.sqlite", free_port(), insecure=True)
        cfg = stack.robotd_config(
            "robotd",
            f"arcos://{path}?baud=9600",
            f"sim://?pose_file={pose}",
            endpoint,
            insecure=True,
            sweep={"settle_s": 0.0},
        )
        yield Rig(stack, emu, stack.robotd(cfg))
    finally:
        stack.close()
        emu.stop()


def _robotctl_status(sock: Path) -> str:
    return subprocess.run(
        [sys.executable, "-m", "robotd.robotctl", "status", "--socket", str(sock)],
        capture_output=True,
        text=True,
        timeout=30,
        cwd=ROOT,
    ).stdout


def _while_the_base_is_away(sock: Path, job_id: int) -> tuple[list[dict[str, Any]], str]:
    """robotd's status every 0.2 s while job `job_id` runs with its base link down, until it
    is back; and `robotctl status` as the job has waited 3 s."""
    seen: list[dict[str, Any]] = []
    text = ""
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        st = request(sock, {"cmd": "status"})
        if (st.get("job") or {}).get("id") == job_id and st["base"]["link"] == "down":
            seen.append(st)
            if not text and len(seen) >= 15:
                text = _robotctl_status(sock)
        elif seen:
            return seen, text
        time.sleep(0.2)
    raise AssertionError(f"job {job_id}'s base link did not go down and come back in 60 s")


def test_status_does_not_say_the_worker_is_silent_while_a_sweep_waits_for_its_base(
    rig: Rig,
) -> None:
    """A learn whose base link goes for 6 s after frame 1 was sent waits for it, the worker's
    answer read meanwhile: status never says NO ANSWER (nothing waits for the worker), and
    the sweep starts again and succeeds once the link is back."""
    job = request(
        rig.sock,
        {"cmd": "sweep", "place": "kitchen", "visit": "A", "frames": 4, "step_deg": 30.0},
    )["job"]
    seen, text = _while_the_base_is_away(rig.sock, job["id"])
    said = [worker_quiet(st["worker"]["unanswered"]) for st in seen]
    done = wait_job(rig.sock, job["id"], 60.0)
    assert (True, [], "succeeded", 1) == (
        len(seen) >= 15,  # 3 s and more of the wait seen
        [w for w in said if w],
        done["state"],
        done["result"].get("link_restarts"),
    ), (len(seen), said, done)
    assert ("NO ANSWER" not in text, "LINK DOWN" in text) == (True, True), text


def test_status_does_not_say_the_worker_is_silent_while_a_sweep_waits_for_its_camera(
    tmp_path: Path,
) -> None:
    """The same wait for a camera that gives no frame for 6 s after its second (the sim
    camera's outage): the worker's answer to frame 1 is read meanwhile, and kept: status
    never says NO ANSWER, and the learn succeeds once the camera is back."""
    from robotd.inprocess import InProcess
    from robotd.settings import load_settings

    stack = Stack(tmp_path)
    endpoint = stack.worker(tmp_path / "places.sqlite", free_port(), insecure=True)
    cfg = stack.robotd_config(
        "robotd",
        "sim://",
        f"sim://?robot=sim&outage_after=2&outage_s={UNPLUGGED_S}",
        endpoint,
        insecure=True,
        sweep={"settle_s": 0.0},
        camera={"lost_wait_s": 30.0},
    )
    rp = InProcess(load_settings(cfg), "sim://?world=demo&place=kitchen&speed=8&seed=3")
    job = rp.store.enqueue("learn", {"place": "kitchen", "visit": "A", "frames": 4})
    t = threading.Thread(target=rp.daemon.run_once)
    t.start()
    said: list[str] = []
    try:
        deadline = time.monotonic() + 60.0
        while rp.daemon.executor.camera_lost_since is None and time.monotonic() < deadline:
            time.sleep(0.05)
        while rp.daemon.executor.camera_lost_since is not None and time.monotonic() < deadline:
            st = rp.daemon.handle({"cmd": "status"})
            said.append(worker_quiet(st["worker"]["unanswered"]))
            time.sleep(0.2)
        t.join(60.0)
        done = rp.store.get(job.id)
    finally:
        rp.daemon.shutdown("test over")
        t.join(10.0)
        rp.close()
        stack.close()
    assert (True, [], "succeeded", 4) == (
        len(said) >= 15,  # 3 s and more of the wait seen
        [w for w in said if w],
        done.state,
        (done.result or {}).get("frames"),
    ), (len(said), said, done.error)
