"""A network that goes silent instead of resetting (a TCP forwarder between robot and
worker stops forwarding, its sockets kept open): no reset reaches the robot, so its
client must find out by itself; a link that comes back must not mix up answers."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from offload.client import OffloadClient
from robotd.errors import ConfigError
from tests.offload.conftest import H, W, same_decision, thread_worker
from tests.offload.tcp_proxy import Proxy

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def worker(db_copy: Path) -> Iterator[str]:
    with thread_worker(db_copy) as ep:
        yield ep


def _port(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


def _answers(c: OffloadClient, n: int) -> list[dict]:
    answers = [c.decision_for("s", i, 30) for i in range(n)]
    return [a.model_dump() for a in answers]  # type: ignore[union-attr]


def _frozen_at_the_end(c: OffloadClient, p: Proxy, frames: list) -> tuple[list[dict], float]:
    """A localise sweep of `frames`, the link through `p` frozen for good once every frame
    is answered; the answers with the final's decision, and when the link froze."""
    c.start_sweep("s", "localise")
    for seq, (h, jpeg) in enumerate(frames):
        c.send_frame("s", seq, h, None, jpeg, W, H)
    got = _answers(c, len(frames))
    p.freeze()
    frozen_at = time.monotonic()
    got.append(c.end_sweep("s", timeout_s=20).decision.model_dump())  # type: ignore[union-attr]
    return got, frozen_at


def test_link_frozen_mid_sweep_then_resumed(
    worker: str, tmp_path: Path, query_frames: list, oracle: list
) -> None:
    """Frozen for 2.5 s with frames in flight: the client's timeouts reconnect, and once the
    link is back every answer is the one the vision library gives, once each, in order."""
    with (
        Proxy(("127.0.0.1", _port(worker))) as p,
        OffloadClient(
            [p.endpoint], tmp_path / "spool", insecure=True, timeout_s=1.0, retries=5
        ) as c,
    ):
        c.start_sweep("s", "localise")
        for seq, (h, jpeg) in enumerate(query_frames):
            if seq == 4:
                p.freeze()
                threading.Timer(2.5, p.resume).start()
            c.send_frame("s", seq, h, None, jpeg, W, H)
        got = _answers(c, len(query_frames))
        got.append(c.end_sweep("s", timeout_s=30).decision.model_dump())  # type: ignore[union-attr]
        new = c.decisions()
    assert [True] * len(oracle) == [same_decision(a, b) for a, b in zip(oracle, got, strict=True)]
    assert list(range(len(query_frames))) == [d.seq for d in new]


def test_link_frozen_for_good_during_the_end_moves_to_the_next_endpoint(
    worker: str, tmp_path: Path, query_frames: list, oracle: list
) -> None:
    """Frozen for good while the end (its timeout 20 s) is unanswered: ZeroMQ heartbeats on
    the robot's connection see it dead within seconds and the client goes to its second
    endpoint (before: it waited out the end's timeout)."""
    with (
        Proxy(("127.0.0.1", _port(worker))) as p,
        OffloadClient(
            [p.endpoint, worker], tmp_path / "spool", insecure=True, timeout_s=1.0, retries=3
        ) as c,
    ):
        got, frozen_at = _frozen_at_the_end(c, p, query_frames)
        took_s = time.monotonic() - frozen_at
    assert [True] * len(oracle) == [same_decision(a, b) for a, b in zip(oracle, got, strict=True)]
    assert took_s < 10.0, took_s


def test_a_short_heartbeat_timeout_fails_over_within_it(
    worker: str, tmp_path: Path, query_frames: list, oracle: list
) -> None:
    """With heartbeats every 0.2 s and a 1 s timeout, a link frozen for good while the end
    is unanswered is given up for the second endpoint within their sum (and some slack for
    a loaded machine), well before the 5 s the default timeout alone would take."""
    ivl_s, timeout_s = 0.2, 1.0
    bound_s = ivl_s + timeout_s + 2.0
    with (
        Proxy(("127.0.0.1", _port(worker))) as p,
        Proxy(("127.0.0.1", _port(worker))) as second,
        OffloadClient(
            [p.endpoint, second.endpoint],
            tmp_path / "spool",
            insecure=True,
            timeout_s=1.0,
            retries=3,
            heartbeat_ivl_s=ivl_s,
            heartbeat_timeout_s=timeout_s,
        ) as c,
    ):
        got, frozen_at = _frozen_at_the_end(c, p, query_frames)
        # the client connects to its second endpoint only when it fails over
        failover_s = second.accepted_at[0] - frozen_at
    assert [True] * len(oracle) == [same_decision(a, b) for a, b in zip(oracle, got, strict=True)]
    assert failover_s < bound_s, failover_s


@pytest.mark.parametrize(("ivl_s", "timeout_s"), [(2.0, 1.0), (1.0, 1.0), (0.0, 5.0)])
def test_a_heartbeat_timeout_not_above_a_positive_interval_is_refused(
    tmp_path: Path, ivl_s: float, timeout_s: float
) -> None:
    """The client refuses heartbeats whose timeout does not exceed their interval, or
    whose interval is not positive, naming both, before it connects anywhere."""
    with pytest.raises(ConfigError, match=r"heartbeat_ivl_s \(.*heartbeat_timeout_s \("):
        OffloadClient(
            ["tcp://127.0.0.1:9"],
            tmp_path / "spool",
            insecure=True,
            heartbeat_ivl_s=ivl_s,
            heartbeat_timeout_s=timeout_s,
        )
