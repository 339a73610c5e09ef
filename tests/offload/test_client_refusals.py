"""The client against a worker that refuses: an image over its limit, an error reply that
names no sweep (an older worker), and a database locked for a while (`busy`)."""

from __future__ import annotations

import contextlib
import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from offload.client import OffloadClient
from offload.codec import encode_image, pack
from offload.protocol import Error
from robotd.errors import OffloadError, WorkerBusyError
from tests.offload.conftest import H, W, fake_worker, render, thread_worker

LIMIT = 20_000  # bytes: a 320x240 PNG of a demo view is larger


@pytest.fixture(scope="module")
def big_png() -> bytes:
    """A 320x240 PNG of a kitchen view, over LIMIT bytes."""
    jpeg = render("kitchen_B", [7.0])[0][1]
    png = encode_image(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR), "png")
    assert len(png) > LIMIT
    return png


def bare_refuser(code: str, message: str) -> contextlib.AbstractContextManager[str]:
    """A ROUTER answering every request with an error naming no sweep (as a worker refusing
    a header it could not read does); its endpoint."""
    reply = pack(Error(code=code, message=message, worker="old"))  # type: ignore[arg-type]
    return fake_worker(lambda parts: reply)


def _error(fn: object) -> str:
    """The message of the OffloadError fn() raises ("" if it returns)."""
    try:
        fn()  # type: ignore[operator]
    except OffloadError as err:
        return str(err)
    return ""


def test_an_image_over_the_workers_limit_fails_the_frame_with_its_message(
    db_copy: Path, tmp_path: Path, big_png: bytes
) -> None:
    """A frame the worker refuses as too large raises its message, not a wait for ever."""
    with (
        thread_worker(db_copy, max_image_bytes=LIMIT) as ep,
        OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=1.0, retries=2) as c,
    ):
        c.start_sweep("big", "localise")
        c.send_frame("big", 0, 7.0, None, big_png, W, H, encoding="png")
        t0 = time.monotonic()
        msg = _error(lambda: c.decision_for("big", 0, timeout_s=3))
        took_s = time.monotonic() - t0
    assert (True, True) == (f"bytes > limit {LIMIT}" in msg, took_s < 1.0)


def test_an_error_naming_no_sweep_fails_the_oldest_frame(tmp_path: Path, big_png: bytes) -> None:
    """An error reply without sweep_id or seq fails the frame in flight with its message."""
    text = "header of 70000 bytes > 65536"
    with (
        bare_refuser("too_large", text) as ep,
        OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=1.0, retries=2) as c,
    ):
        c.start_sweep("s", "localise")
        c.send_frame("s", 0, 7.0, None, big_png, W, H, encoding="png")
        msg = _error(lambda: c.decision_for("s", 0, timeout_s=3))
    assert f"too_large: {text} (worker old rejected frame 0 of sweep s)" == msg


def test_a_hello_refused_by_an_error_naming_no_sweep_says_so(tmp_path: Path) -> None:
    """A ping answered `bad_version` in this robot's version (a newer worker) raises the
    mismatch, both versions named: the worker's as its message says."""
    with (
        bare_refuser("bad_version", "protocol version 2, this side speaks 3") as ep,
        OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=0.5, retries=1) as c,
    ):
        msg = _error(lambda: c.ping(timeout_s=2))
    assert (
        f"the worker at {ep} speaks protocol 3, this robotd 2: upgrade robotd and the workers"
        " together (docs/offload.md, Upgrading)"
    ) == msg


def test_a_frame_over_the_welcomes_limit_is_refused_before_it_is_spooled(
    db_copy: Path, tmp_path: Path, big_png: bytes
) -> None:
    """After a hello, a frame larger than the worker's max_image_bytes is refused at once."""
    with (
        thread_worker(db_copy, max_image_bytes=LIMIT) as ep,
        OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=1.0) as c,
    ):
        c.ping(timeout_s=5)
        c.start_sweep("big", "localise")
        msg = _error(lambda: c.send_frame("big", 0, 7.0, None, big_png, W, H, encoding="png"))
        spooled = c.spool.seqs("big")
    assert (True, []) == (f"bytes > the worker's limit {LIMIT}" in msg, spooled)


# --- a database locked by another process: `busy` ------------------------------------------
LEARN = render("living_A", list(range(0, 360, 60)))  # 6 views of a place not in the db


@contextlib.contextmanager
def locked(db: Path) -> Iterator[sqlite3.Connection]:
    """Another connection holding `db`'s write lock until the block ends (or it rolls back)."""
    other = sqlite3.connect(db, isolation_level=None, check_same_thread=False)
    other.execute("BEGIN IMMEDIATE")
    try:
        yield other
    finally:
        if other.in_transaction:
            other.execute("ROLLBACK")
        other.close()


@pytest.fixture
def quick_lock_wait(monkeypatch: pytest.MonkeyPatch) -> None:
    """Workers started from here wait 0.2 s, not 5, for another process's write lock."""
    monkeypatch.setattr("vision.db_file.BUSY_TIMEOUT_S", 0.2)


def _learn(c: OffloadClient, sweep: str) -> None:
    c.start_sweep(sweep, "learn", "lab", "A")
    for seq, (h, jpeg) in enumerate(LEARN):
        c.send_frame(sweep, seq, h, None, jpeg, W, H)
    assert all(c.decision_for(sweep, s, 10) is not None for s in range(len(LEARN)))


@pytest.mark.usefixtures("quick_lock_wait")
def test_an_end_the_worker_is_busy_for_is_sent_again(db_copy: Path, tmp_path: Path) -> None:
    """A learn's end answered busy while the database is locked is stored once it is free."""
    with (
        thread_worker(db_copy) as ep,
        OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=2.0, retries=3) as c,
    ):
        _learn(c, "teach")
        with locked(db_copy) as other:
            unlock = threading.Timer(0.5, lambda: other.execute("ROLLBACK"))
            unlock.start()
            try:
                final = c.end_sweep("teach", timeout_s=10)
            finally:
                unlock.join(5)
    assert ("lab", "A", 6) == (final.visit["place"], final.visit["visit"], final.visit["sets"])  # type: ignore[index]


@pytest.mark.usefixtures("quick_lock_wait")
def test_a_sweep_given_up_on_busy_is_kept_and_ends_later(db_copy: Path, tmp_path: Path) -> None:
    """Busy past the retry budget raises WorkerBusyError; the spool stays and a later end
    stores the visit."""
    with (
        thread_worker(db_copy) as ep,
        OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=2.0, retries=1) as c,
    ):
        _learn(c, "teach")
        with locked(db_copy), pytest.raises(WorkerBusyError):
            c.end_sweep("teach", timeout_s=10)
        spooled = c.spool.seqs("teach")
        final = c.end_sweep("teach", timeout_s=10)
    assert (list(range(6)), 6) == (spooled, final.visit["sets"])  # type: ignore[index]
