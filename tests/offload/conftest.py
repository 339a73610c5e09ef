"""Fixtures for the offload tests: rendered views of the demo world, a taught database,
workers in threads and in real processes, and bounded raw-socket helpers."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import pytest
import zmq

from hal.world.equirect import render_view
from offload import keys
from offload.codec import encode, encode_image
from offload.pool import Broker
from offload.pool_worker import serve_connect
from offload.protocol import Frame
from offload.transport import serve_bind
from offload.worker import Worker

ROOT = Path(__file__).resolve().parents[2]
PANOS = ROOT / "hal" / "world" / "demo" / "panos"
W, H = 320, 240  # small views keep SIFT quick on a shared 2-core machine
QUERY_HEADINGS = [7.0 + 10 * i for i in range(8)]


def render(pano: str, headings: list[float]) -> list[tuple[float, bytes]]:
    """JPEG views of a demo panorama at the given headings."""
    img = cv2.imread(str(PANOS / f"{pano}.jpg"))
    assert img is not None, f"demo panorama {pano} missing"
    return [(float(h), encode_image(render_view(img, h, W, H), "jpeg")) for h in headings]


def frame_parts(
    sweep: str, seq: int, shot: tuple[float, bytes], mode: str = "localise", **names: str
) -> list[bytes]:
    """A frame request as a robot sends it: the header of a W x H JPEG view `shot`
    (heading, bytes) and the image; `names` the place and visit of a learn."""
    h, jpeg = shot
    f = Frame(
        sweep_id=sweep,
        seq=seq,
        mode=mode,  # type: ignore[arg-type]
        heading_deg=h,
        width=W,
        height=H,
        nbytes=len(jpeg),
        **names,  # type: ignore[arg-type]
    )
    return encode(f, jpeg)


@pytest.fixture(scope="session")
def query_frames() -> list[tuple[float, bytes]]:
    """Eight views of the kitchen from visit B (the database holds visit A)."""
    return render("kitchen_B", QUERY_HEADINGS)


@pytest.fixture(scope="session")
def learn_frames() -> dict[str, list[tuple[float, bytes]]]:
    """Full 36-view sweeps of visit A of two places."""
    return {p: render(f"{p}_A", list(range(0, 360, 10))) for p in ("kitchen", "office")}


@pytest.fixture(scope="session")
def taught_db(
    tmp_path_factory: pytest.TempPathFactory, learn_frames: dict[str, list[tuple[float, bytes]]]
) -> Path:
    """A keypoint database holding kitchen/A and office/A (made once per session)."""
    from vision.config import preset
    from vision.database import KeypointDB

    path = tmp_path_factory.mktemp("db") / "taught.sqlite"
    with KeypointDB(path) as db:
        for place, frames in learn_frames.items():
            db.add_visit(place, "A", frames, config=preset("default"))
    return path


@pytest.fixture
def db_copy(tmp_path: Path, taught_db: Path) -> Path:
    """A private copy of the taught database."""
    dst = tmp_path / "db.sqlite"
    shutil.copy(taught_db, dst)
    return dst


@pytest.fixture(scope="session")
def oracle(taught_db: Path, query_frames: list[tuple[float, bytes]]) -> list[dict]:
    """The decisions the vision library itself gives for the query sweep, then the final."""
    from vision.config import preset
    from vision.database import KeypointDB
    from vision.extract import decode
    from vision.session import Localiser

    with KeypointDB(taught_db) as db:
        sweep = Localiser(db, preset("default")).start()
        out = [sweep.add_frame(decode(b), h).model_dump() for h, b in query_frames]
        out.append(sweep.finish().model_dump())
    return out


HEADING_TOLERANCE_DEG = 1e-6


def same_decision(a: dict, b: dict) -> bool:
    """Decisions agree on everything but timings, their headings within
    HEADING_TOLERANCE_DEG (two workers' refined headings differ by float noise, ~1e-8 deg)."""
    keys = ("frame_count", "scores", "ranking", "best_place", "ratio", "status", "safe")
    ha, hb = a["heading_deg"], b["heading_deg"]
    close = (ha is None) == (hb is None) and (
        ha is None or abs((ha - hb + 180.0) % 360.0 - 180.0) <= HEADING_TOLERANCE_DEG
    )
    return close and {k: a[k] for k in keys} == {k: b[k] for k in keys}


@contextlib.contextmanager
def thread_worker(
    db: Path, keys_dir: Path | None = None, insecure: bool = True, **kw: object
) -> Iterator[str]:
    """A worker serving in a thread of this process; yields its endpoint."""
    stop, eps, errors = threading.Event(), [], []

    def run() -> None:
        try:
            w = Worker(db, **kw)  # type: ignore[arg-type]  # SQLite wants its own thread
            try:
                serve_bind(w, "tcp://127.0.0.1:*", keys_dir, insecure, stop, eps.append)
            finally:
                w.close()
        except BaseException as err:  # surfaced to the test below
            errors.append(err)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    deadline = time.monotonic() + 30
    while not eps and not errors and time.monotonic() < deadline:
        time.sleep(0.02)
    if errors:
        raise errors[0]
    try:
        yield eps[0]
    finally:
        stop.set()
        t.join(10)


def run_offload(*args: object, timeout_s: float = 120) -> subprocess.CompletedProcess[str]:
    """`offload ARGS` as a real process of its own (bounded: a hang fails by its timeout)."""
    return subprocess.run(
        [sys.executable, "-m", "offload.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        cwd=ROOT,
    )


def free_port() -> int:
    """A TCP port free right now on 127.0.0.1."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def spawn(args: list[str], log: Path, module: str = "offload.cli") -> subprocess.Popen:
    """Run `offload ARGS` (`python -m MODULE ARGS`) as a real process, logging to `log`."""
    out = open(log, "ab")  # noqa: SIM115 - owned by the process
    return subprocess.Popen(
        [sys.executable, "-m", module, *args],
        stdout=out,
        stderr=subprocess.STDOUT,
        cwd=ROOT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


@contextlib.contextmanager
def secure_serve(tmp_path: Path, key_dir: Path) -> Iterator[tuple[str, Path]]:
    """A real `offload serve` (JSON logs) with the keys of `key_dir` on a free loopback
    port, once it logs `serving`; yields its endpoint and its log, and kills it after."""
    log = tmp_path / "w.log"
    ep = f"tcp://127.0.0.1:{free_port()}"
    args = ["serve", "--db", str(tmp_path / "p.sqlite"), "--bind", ep, "--keys", str(key_dir)]
    proc = spawn([*args, "--json-logs"], log)
    try:
        deadline = time.monotonic() + 30
        while '"serving"' not in log.read_text() and time.monotonic() < deadline:
            assert proc.poll() is None, log.read_text()
            time.sleep(0.1)
        yield ep, log
    finally:
        kill(proc)


def wait_log(path: Path, text: str, timeout_s: float) -> bool:
    """Whether `text` appears in the log file `path` (a spawned process's) within
    `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if text in path.read_text(errors="replace"):
            return True
        time.sleep(0.02)
    return False


def wait_welcome(endpoint: str, timeout_s: float = 30.0) -> None:
    """Block until an insecure worker at `endpoint` answers hello."""
    from offload.codec import decode, pack
    from offload.protocol import Hello

    deadline = time.monotonic() + timeout_s
    with dealer(endpoint) as s:
        while time.monotonic() < deadline:
            s.send(pack(Hello()))
            if s.poll(500):
                decode(s.recv_multipart())
                return
    raise TimeoutError(f"no worker at {endpoint}")


def kill(proc: subprocess.Popen) -> None:
    """SIGKILL a process we started and reap it."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
    proc.wait(10)


@contextlib.contextmanager
def dealer(
    endpoint: str, ctx: zmq.Context | None = None, setup: object = None
) -> Iterator[zmq.Socket]:
    """A raw DEALER socket (linger 0), optionally configured by setup(sock)."""
    own = ctx is None
    c = ctx or zmq.Context()
    s = c.socket(zmq.DEALER)
    s.linger = 0
    if callable(setup):
        setup(s)
    s.connect(endpoint)
    try:
        yield s
    finally:
        s.close(linger=0)
        if own:
            c.term()


@contextlib.contextmanager
def fake_worker(answer: Callable[[list[bytes]], bytes | None]) -> Iterator[str]:
    """A bound ROUTER on 127.0.0.1 (insecure) answering each request with `answer(parts)`
    (None: no answer), where a real worker would not (stuck, another protocol version);
    yields its endpoint."""
    ctx = zmq.Context()
    sock = ctx.socket(zmq.ROUTER)
    sock.linger = 0
    port = sock.bind_to_random_port("tcp://127.0.0.1")
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            if sock.poll(50):
                ident, *parts = sock.recv_multipart()
                reply = answer(parts)
                if reply is not None:
                    sock.send_multipart([ident, reply])

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        yield f"tcp://127.0.0.1:{port}"
    finally:
        stop.set()
        t.join(5)
        sock.close(linger=0)
        ctx.term()


def request(sock: zmq.Socket, parts: list[bytes], timeout_s: float = 10.0) -> list[bytes] | None:
    """Send parts, return the reply parts, or None if none came within timeout_s."""
    sock.send_multipart(parts)
    if not sock.poll(int(timeout_s * 1000)):
        return None
    return sock.recv_multipart()


@contextlib.contextmanager
def robot(ep: str, key_dir: Path, name: str) -> Iterator[zmq.Socket]:
    """A raw CURVE DEALER holding robot `name`'s key pair."""
    pair = keys.load_keypair(key_dir / f"{name}.key_secret")
    server = keys.load_public(key_dir / "worker.key")
    with dealer(ep, setup=lambda s: keys.make_client(s, pair, server)) as s:
        yield s


@contextlib.contextmanager
def broker_thread(
    keys_dir: Path | None = None,
    frontend: str = "tcp://127.0.0.1:*",
    backend: str = "tcp://127.0.0.1:*",
    heartbeat_s: float = 0.2,
    liveness: int = 10,
) -> Iterator[tuple[Broker, str, str]]:
    """A pool broker serving in a thread (CURVE with `keys_dir`, else insecure); yields it
    and its bound frontend and backend, and stops it on the way out."""
    stop, eps = threading.Event(), []
    broker = Broker(
        frontend,
        backend,
        keys_dir,
        insecure=keys_dir is None,
        heartbeat_s=heartbeat_s,
        liveness=liveness,
    )
    t = threading.Thread(
        target=broker.run, args=(stop, lambda f, b: eps.extend([f, b])), daemon=True
    )
    t.start()
    deadline = time.monotonic() + 5
    while len(eps) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert 2 == len(eps), "the broker did not bind"
    try:
        yield broker, eps[0], eps[1]
    finally:
        stop.set()
        t.join(10)


def members_after(b: Broker, want: int, timeout_s: float) -> int:
    """The broker's number of workers once it is `want`, or after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while len(b.members) != want and time.monotonic() < deadline:
        time.sleep(0.02)
    return len(b.members)


@contextlib.contextmanager
def joined_worker(
    broker: Broker,
    backend: str,
    db: Path,
    keys_dir: Path | None = None,
    heartbeat_s: float = 0.2,
    name: str | None = None,
) -> Iterator[None]:
    """A real Worker on `db` (named `name`) serving `broker` from a thread, with the
    worker key of `keys_dir` or insecure, until the block ends."""
    stop = threading.Event()

    def work() -> None:
        w = Worker(db) if name is None else Worker(db, name=name)  # SQLite: its own thread
        try:
            serve_connect(
                w, backend, keys_dir, keys_dir is None, stop=stop, heartbeat_s=heartbeat_s
            )
        finally:
            w.close()

    t = threading.Thread(target=work, daemon=True)
    t.start()
    try:
        deadline = time.monotonic() + 20
        while not broker.members and time.monotonic() < deadline:
            time.sleep(0.02)
        assert broker.members, "the worker did not join"
        yield
    finally:
        stop.set()
        t.join(10)


@contextlib.contextmanager
def secure_pool(db: Path, key_dir: Path, heartbeat_s: float = 0.2) -> Iterator[tuple[Broker, str]]:
    """A CURVE broker in a thread with one real Worker joined (in a thread of its own, with
    the worker key of `key_dir`), both beating every `heartbeat_s`; yields the broker and
    its frontend."""
    with (
        broker_thread(key_dir, heartbeat_s=heartbeat_s) as (broker, front, back),
        joined_worker(broker, back, db, keys_dir=key_dir, heartbeat_s=heartbeat_s),
    ):
        yield broker, front
