"""`worker`, robotd's check of its link to each offload worker: a real CURVE worker on
loopback answering with its places, an endpoint nobody listens on, a robot key the worker
does not authorise, the wrong worker public key; and robotctl worker's output and exit."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from offload import keys
from robotd.inprocess import InProcess
from robotd.settings import load_settings
from robotd.stack import Stack, free_port
from tests.offload.conftest import (
    broker_thread,
    joined_worker,
    members_after,
    render,
    thread_worker,
)

pytestmark = pytest.mark.timeout(120)
ROOT = Path(__file__).resolve().parents[2]
SIM = "sim://?world=demo&place=kitchen&speed=8&heading=37&seed=5"
PLACES = ["office", "kitchen"]


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, str]]:
    """A CURVE worker in a thread whose database holds two places (two views each),
    serving the robot of its keys folder; yields that folder and the worker's endpoint."""
    from vision.config import preset
    from vision.database import KeypointDB

    root = tmp_path_factory.mktemp("lab")
    keys.init_keys(root / "keys")
    with KeypointDB(root / "places.sqlite") as db:
        for place in PLACES:
            db.add_visit(place, "A", render(f"{place}_A", [0.0, 90.0]), config=preset("default"))
    with thread_worker(root / "places.sqlite", keys_dir=root / "keys", insecure=False) as ep:
        yield root / "keys", ep


@pytest.fixture
def strangers(tmp_path: Path) -> Path:
    """Another lab's keys: its robot is not authorised by the lab's worker, and its
    worker.key is not that worker's."""
    keys.init_keys(tmp_path / "other")
    return tmp_path / "other"


def _robotd(tmp_path: Path, endpoints: list[str], key_dir: Path, server_dir: Path) -> InProcess:
    cfg = Stack(tmp_path).robotd_config(
        "r",
        "sim://",
        "sim://?robot=sim",
        endpoints[0],
        worker={
            "endpoints": endpoints,
            "server_public_key": str(server_dir / "worker.key"),
            "client_key": str(key_dir / "robot.key_secret"),
        },
    )
    return InProcess(load_settings(cfg), SIM)


def _check(tmp_path: Path, endpoints: list[str], key_dir: Path, server_dir: Path) -> Any:
    rp = _robotd(tmp_path, endpoints, key_dir, server_dir)
    try:
        t0 = time.monotonic()
        reply = rp.daemon.handle({"cmd": "worker", "timeout_s": 1.5})
        return reply, time.monotonic() - t0
    finally:
        rp.close()


def test_a_worker_that_answers_lists_its_places(tmp_path: Path, lab: tuple[Path, str]) -> None:
    """The worker answers with its name, its places sorted and its image limit."""
    key_dir, ep = lab
    reply, _ = _check(tmp_path, [ep], key_dir, key_dir)
    e = reply["endpoints"][0]
    assert (True, True, "ok", ep, sorted(PLACES), 4 * 2**20, None) == (
        reply["all_ok"],
        e["ok"],
        e["kind"],
        e["endpoint"],
        e["places"],
        e["max_image_bytes"],
        e["error"],
    ), e
    assert e["worker"] and e["answered_ms"] < 1500


def test_nothing_listening_is_named(tmp_path: Path, lab: tuple[Path, str]) -> None:
    """An endpoint with nothing listening: not ok, no_listener, the error naming it."""
    key_dir, _ = lab
    dead = f"tcp://127.0.0.1:{free_port()}"
    reply, _ = _check(tmp_path, [dead], key_dir, key_dir)
    e = reply["endpoints"][0]
    assert (False, False, "no_listener", True, ["CONNECT_RETRIED"]) == (
        reply["all_ok"],
        e["ok"],
        e["kind"],
        f"nothing accepted a TCP connection at {dead}" in e["error"],
        e["events"],
    ), e


def test_a_robot_key_not_authorised_says_to_add_it(
    tmp_path: Path, lab: tuple[Path, str], strangers: Path
) -> None:
    """A robot key the worker does not hold: unauthorised, told to `offload keys add`,
    at once (HANDSHAKE_FAILED_AUTH ends the wait, ZeroMQ does not try again)."""
    key_dir, ep = lab
    reply, took_s = _check(tmp_path, [ep], strangers, key_dir)
    e = reply["endpoints"][0]
    assert (False, "unauthorised", True, True) == (
        e["ok"],
        e["kind"],
        "offload keys add DIR NAME" in e["error"],
        "HANDSHAKE_FAILED_AUTH" in e["events"],
    ), e
    assert took_s < 1.0


def test_the_wrong_worker_key_names_the_setting(
    tmp_path: Path, lab: tuple[Path, str], strangers: Path
) -> None:
    """worker.server_public_key not the worker's key: handshake_failed, naming the setting
    and its file, at once."""
    key_dir, ep = lab
    reply, took_s = _check(tmp_path, [ep], key_dir, strangers)
    e = reply["endpoints"][0]
    want = f"check that worker.server_public_key ({strangers / 'worker.key'}) is that worker's"
    assert (False, "handshake_failed", True) == (e["ok"], e["kind"], want in e["error"]), e
    assert took_s < 1.0


def test_a_port_that_never_speaks_zeromq_is_no_handshake(
    tmp_path: Path, lab: tuple[Path, str]
) -> None:
    """A TCP port that accepts and says nothing (a worker SIGSTOPped; the kernel accepts
    for it): no_handshake after the timeout, only CONNECTED seen."""
    key_dir, _ = lab
    with socket.socket() as mute:
        mute.bind(("127.0.0.1", 0))
        mute.listen(4)
        ep = f"tcp://127.0.0.1:{mute.getsockname()[1]}"
        reply, _ = _check(tmp_path, [ep], key_dir, key_dir)
    e = reply["endpoints"][0]
    assert (False, "no_handshake", ["CONNECTED"]) == (e["ok"], e["kind"], e["events"]), e


def test_each_endpoint_is_checked_and_reported_in_order(
    tmp_path: Path, lab: tuple[Path, str]
) -> None:
    """Two endpoints, one answering and one dead: both reported, in the settings' order,
    checked together (about one timeout, not two)."""
    key_dir, ep = lab
    dead = f"tcp://127.0.0.1:{free_port()}"
    reply, took_s = _check(tmp_path, [dead, ep], key_dir, key_dir)
    got = [(e["endpoint"], e["ok"]) for e in reply["endpoints"]]
    assert ([(dead, False), (ep, True)], False) == (got, reply["all_ok"])
    assert took_s < 2.5


def _ctl(sock: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "robotd.robotctl", "worker", "--socket", str(sock), *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )


def _robotd_process(tmp_path: Path, endpoint: str, key_dir: Path) -> tuple[Stack, Path]:
    stack = Stack(tmp_path)
    (tmp_path / "keys").symlink_to(key_dir)
    cfg = stack.robotd_config("robotd", "sim://?speed=4", "sim://?robot=sim", endpoint)
    try:
        return stack, stack.robotd(cfg)
    except BaseException:
        stack.close()
        raise


def test_robotctl_worker_prints_the_worker_and_exits_0(
    tmp_path: Path, lab: tuple[Path, str]
) -> None:
    """`robotctl worker` against a robotd process whose worker answers: one line naming the
    endpoint, the worker and its places; exit 0."""
    key_dir, ep = lab
    stack, sock = _robotd_process(tmp_path, ep, key_dir)
    try:
        r = _ctl(sock)
    finally:
        stack.close()
    line = f"{ep}: ok, worker "
    assert (0, True, True, 1) == (
        r.returncode,
        r.stdout.startswith(line),
        "2 places (kitchen, office)" in r.stdout,
        len(r.stdout.splitlines()),
    ), (r.stdout, r.stderr)


def test_robotctl_worker_says_why_and_exits_1(tmp_path: Path, lab: tuple[Path, str]) -> None:
    """`robotctl worker` whose endpoint has nothing listening: its line says so, exit 1;
    with --json the reply, exit 1 too."""
    key_dir, _ = lab
    dead = f"tcp://127.0.0.1:{free_port()}"
    stack, sock = _robotd_process(tmp_path, dead, key_dir)
    try:
        r = _ctl(sock, "--timeout", "0.5")
        rj = _ctl(sock, "--timeout", "0.5", "--json")
    finally:
        stack.close()
    want = f"{dead}: FAILED (no_listener): nothing accepted a TCP connection at {dead}"
    reply = json.loads(rj.stdout)
    assert (1, True, 1, "no_listener") == (
        r.returncode,
        r.stdout.startswith(want),
        rj.returncode,
        reply["endpoints"][0]["kind"],
    ), (r.stdout, r.stderr)


def test_robotctl_worker_without_robotd_exits_3(tmp_path: Path) -> None:
    """No robotd on the socket: exit 3, as every command."""
    r = _ctl(tmp_path / "none.sock")
    assert 3 == r.returncode, r.stderr


def test_a_job_waiting_for_its_worker_says_why(
    tmp_path: Path, lab: tuple[Path, str], strangers: Path
) -> None:
    """A sweep whose robot key the worker does not authorise waits for the worker as
    before, and its job_waiting says why: the link check's `unauthorised`, in the wait."""
    _, ep = lab
    cfg = Stack(tmp_path).robotd_config(
        "r",
        "sim://?speed=8",
        "sim://?robot=sim",
        ep,
        worker={
            "server_public_key": str(lab[0] / "worker.key"),
            "client_key": str(strangers / "robot.key_secret"),
            "reply_timeout_s": 0.5,
            "retries": 0,
            "decision_timeout_s": 2.0,
        },
        sweep={"settle_s": 0.0},
        jobs={"retry_after_s": 1.0, "max_attempts": 2},
    )
    rp = InProcess(load_settings(cfg), SIM)
    q = rp.bus.subscribe()
    try:
        rp.run("localise", frames=3)
    finally:
        rp.close()
    events = []
    while not q.empty():
        events.append(q.get())
    (waiting,) = [e for e in events if e.get("event") == "job_waiting"]
    assert [(ep, "unauthorised")] == [(w["endpoint"], w["kind"]) for w in waiting["link"]]


def test_a_host_name_that_does_not_resolve_is_named(tmp_path: Path, lab: tuple[Path, str]) -> None:
    """An endpoint whose host name does not resolve (the example's laptop.local without
    mDNS, a typo): no_host naming the host, not 'nothing accepted a TCP connection'."""
    key_dir, _ = lab
    ep = f"tcp://nosuchhost.invalid:{free_port()}"
    reply, _ = _check(tmp_path, [ep], key_dir, key_dir)
    e = reply["endpoints"][0]
    assert ("no_host", True) == (
        e["kind"],
        e["error"].startswith(f"the host name 'nosuchhost.invalid' of {ep} does not resolve"),
    ), e


def test_a_pool_brokers_backend_port_says_to_give_its_frontend(
    tmp_path: Path, lab: tuple[Path, str]
) -> None:
    """A robot pointed at a pool broker's --backend (workers only) is unauthorised there,
    and the error names the --frontend as well as `offload keys add`."""
    key_dir, _ = lab
    with broker_thread(key_dir) as (_, _, back):
        reply, _ = _check(tmp_path, [back], key_dir, key_dir)
    e = reply["endpoints"][0]
    assert ("unauthorised", True) == (e["kind"], "give the robot its --frontend" in e["error"]), e


def test_robotctl_worker_behind_a_pool_says_it_reached_the_pool(
    tmp_path: Path, lab: tuple[Path, str]
) -> None:
    """`robotctl worker` against a pool broker with two workers: its line says it reached
    a pool broker, how many workers are up and their names, and which one answered, not
    that worker as if it were the only one; --json has them as `pool`."""
    key_dir, _ = lab
    with (
        broker_thread(key_dir) as (broker, front, back),
        joined_worker(broker, back, tmp_path / "p.sqlite", keys_dir=key_dir, name="laptop-a"),
        joined_worker(broker, back, tmp_path / "p.sqlite", keys_dir=key_dir, name="laptop-b"),
    ):
        members_after(broker, 2, 10)
        stack, sock = _robotd_process(tmp_path, front, key_dir)
        try:
            r = _ctl(sock)
            rj = _ctl(sock, "--json")
        finally:
            stack.close()
    head = f"{front}: ok, pool broker, 2 workers up (laptop-a, laptop-b); worker laptop-"
    pool = json.loads(rj.stdout)["endpoints"][0]["pool"]
    assert (0, True, True, {"workers_up": 2, "workers": ["laptop-a", "laptop-b"]}) == (
        r.returncode,
        r.stdout.startswith(head),
        " answered: 0 places, images up to " in r.stdout,
        pool,
    ), (r.stdout, r.stderr)
