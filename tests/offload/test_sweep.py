"""Whole sweeps through OffloadClient over real sockets: localise, learn then localise."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import zmq

from offload.client import OffloadClient
from robotd.errors import ConfigError, WorkerUnavailableError
from tests.offload.conftest import H, W, same_decision, thread_worker


def test_localise_sweep_matches_vision(
    db_copy: Path, tmp_path: Path, query_frames: list, oracle: list
) -> None:
    """Every incremental decision and the final equal the vision library's own."""
    with (
        thread_worker(db_copy) as ep,
        OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=20) as c,
    ):
        c.start_sweep("s1", "localise")
        for seq, (h, jpeg) in enumerate(query_frames):
            c.send_frame("s1", seq, h, (0.0, 0.0, h), jpeg, W, H)
        got = [c.decision_for("s1", i, 20) for i in range(len(query_frames))]
        final = c.end_sweep("s1", timeout_s=30)
    dumps = [d.model_dump() for d in got] + [final.decision.model_dump()]  # type: ignore[union-attr]
    assert [True] * len(oracle) == [same_decision(a, b) for a, b in zip(oracle, dumps, strict=True)]


def test_decisions_carry_sweep_seq_and_timings(
    db_copy: Path, tmp_path: Path, query_frames: list
) -> None:
    """A decision names its sweep and seq and reports per-stage timings."""
    with (
        thread_worker(db_copy) as ep,
        OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=20) as c,
    ):
        c.start_sweep("s2", "localise")
        h, jpeg = query_frames[0]
        c.send_frame("s2", 0, h, None, jpeg, W, H)
        d = c.decisions(timeout_s=20)[0]
    assert ("s2", 0, {"decode", "extract", "match", "score", "total"}) == (
        d.sweep_id,
        d.seq,
        set(d.timings_ms) & {"decode", "extract", "match", "score", "total"},
    )


def test_decisions_without_waiting_takes_an_answer_that_came(
    db_copy: Path, tmp_path: Path, query_frames: list
) -> None:
    """decisions(0), as robotd reads them between frames, returns the answers that have
    come, and the client no longer counts them as waiting (robotctl status)."""
    with (
        thread_worker(db_copy) as ep,
        OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=20) as c,
    ):
        c.start_sweep("s4", "localise")
        h, jpeg = query_frames[0]
        c.send_frame("s4", 0, h, None, jpeg, W, H)
        got: list = []
        deadline = time.monotonic() + 20  # the worker answers in well under a second
        while not got and time.monotonic() < deadline:
            time.sleep(0.1)  # the robot turning to its next frame
            got = c.decisions(timeout_s=0.0)
        left = c.waiting()
    assert ([0], None) == ([d.seq for d in got], left)


def test_spool_emptied_after_final(db_copy: Path, tmp_path: Path, query_frames: list) -> None:
    """Once the final arrives the sweep's frames leave the spool."""
    with (
        thread_worker(db_copy) as ep,
        OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=20) as c,
    ):
        c.start_sweep("s3", "localise")
        for seq, (h, jpeg) in enumerate(query_frames[:2]):
            c.send_frame("s3", seq, h, None, jpeg, W, H)
        c.end_sweep("s3")
    assert [] == list((tmp_path / "spool").iterdir())


def test_learn_then_localise(tmp_path: Path, learn_frames: dict, query_frames: list) -> None:
    """Two places taught through the link are then recognised through it."""
    with (
        thread_worker(tmp_path / "new.sqlite") as ep,
        OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=20) as c,
    ):
        infos = []
        for place, frames in learn_frames.items():
            c.start_sweep(f"learn-{place}", "learn", place, "A")
            for seq, (h, jpeg) in enumerate(frames):
                c.send_frame(f"learn-{place}", seq, h, None, jpeg, W, H)
            infos.append(c.end_sweep(f"learn-{place}", timeout_s=60).visit["sets"])  # type: ignore[index]
        c.start_sweep("where", "localise")
        for seq, (h, jpeg) in enumerate(query_frames):
            c.send_frame("where", seq, h, None, jpeg, W, H)
        final = c.end_sweep("where")
    assert ([36, 36], "kitchen") == (infos, final.decision.best_place)  # type: ignore[union-attr]


def test_window_bounds_frames_in_flight(tmp_path: Path, query_frames: list) -> None:
    """Against a silent peer the client sends at most max_in_flight frames, then waits."""
    ctx = zmq.Context()
    peer = ctx.socket(zmq.ROUTER)
    peer.linger = 0
    port = peer.bind_to_random_port("tcp://127.0.0.1")
    c = OffloadClient(
        [f"tcp://127.0.0.1:{port}"],
        tmp_path / "spool",
        insecure=True,
        max_in_flight=2,
        timeout_s=0.5,
        retries=0,
    )
    try:
        c.start_sweep("s", "localise")
        for seq in (0, 1):
            c.send_frame("s", seq, 0.0, None, query_frames[seq][1], W, H)
        with pytest.raises(WorkerUnavailableError):
            c.send_frame("s", 2, 0.0, None, query_frames[2][1], W, H)
        received = 0
        while peer.poll(200):
            peer.recv_multipart()
            received += 1
    finally:
        c.close()
        peer.close(linger=0)
        ctx.term()
    assert 2 == received


def test_no_worker_is_a_clear_error(tmp_path: Path, query_frames: list) -> None:
    """With nothing listening, the error names the endpoint and `offload serve`."""
    from tests.offload.conftest import free_port

    ep = f"tcp://127.0.0.1:{free_port()}"
    c = OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=0.3, retries=1)
    t0 = time.monotonic()
    try:
        c.start_sweep("s", "localise")
        with pytest.raises(WorkerUnavailableError) as info:
            c.send_frame("s", 0, 0.0, None, query_frames[0][1], W, H)
            c.end_sweep("s", timeout_s=0.3)
    finally:
        c.close()
    assert (True, True, True) == (
        ep in str(info.value),
        "offload serve" in str(info.value),
        time.monotonic() - t0 < 5,
    )


def test_frame_stays_spooled_when_no_worker(tmp_path: Path, query_frames: list) -> None:
    """A frame the robot captured is on disk even when no worker ever answered."""
    from tests.offload.conftest import free_port

    c = OffloadClient(
        [f"tcp://127.0.0.1:{free_port()}"],
        tmp_path / "spool",
        insecure=True,
        timeout_s=0.2,
        retries=0,
    )
    try:
        c.start_sweep("s", "localise")
        c.send_frame("s", 0, 0.0, None, query_frames[0][1], W, H)
        with pytest.raises(WorkerUnavailableError):
            c.end_sweep("s", timeout_s=0.2)
    finally:
        c.close()
    assert [0] == c.spool.seqs("s")


def test_client_without_keys_refused(tmp_path: Path) -> None:
    """Secure by default: no keys and no insecure=True is a configuration error."""
    with pytest.raises(ConfigError):
        OffloadClient(["tcp://127.0.0.1:1"], tmp_path)


def test_rejected_frame_raises_offload_error(db_copy: Path, tmp_path: Path) -> None:
    """A frame the worker cannot decode surfaces as an OffloadError naming bad_image."""
    from robotd.errors import OffloadError

    with (
        thread_worker(db_copy) as ep,
        OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=20) as c,
    ):
        c.start_sweep("bad", "localise")
        c.send_frame("bad", 0, 0.0, None, b"\xff\xd8 not a jpeg", W, H)
        with pytest.raises(OffloadError, match="bad_image"):
            c.decision_for("bad", 0, timeout_s=20)


def test_empty_pool_is_a_clear_error(tmp_path: Path, query_frames: list) -> None:
    """A broker with no workers makes the client give up saying so."""
    import threading

    from offload.pool import Broker

    stop, eps = threading.Event(), []
    broker = Broker("tcp://127.0.0.1:*", "tcp://127.0.0.1:*", insecure=True)
    t = threading.Thread(
        target=broker.run, args=(stop, lambda f, b: eps.extend([f, b])), daemon=True
    )
    t.start()
    while len(eps) < 2:
        time.sleep(0.02)
    c = OffloadClient([eps[0]], tmp_path / "spool", insecure=True, timeout_s=0.3, retries=1)
    try:
        c.start_sweep("s", "localise")
        c.send_frame("s", 0, 0.0, None, query_frames[0][1], W, H)
        with pytest.raises(WorkerUnavailableError, match="no worker available"):
            c.end_sweep("s", timeout_s=0.3)
    finally:
        c.close()
        stop.set()
        t.join(5)
