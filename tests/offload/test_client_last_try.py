"""A client's WorkerUnavailableError says what its last try heard, and a hint fitting that:
a pool broker's `no_worker` met on an earlier try, at another endpoint, is not kept in an
error whose last try heard nothing, and a last try the broker answered does not ask about
the keys it got past. Real CURVE broker (no worker), a port nothing listens on, real
keys."""

from __future__ import annotations

from pathlib import Path

import pytest

from offload import keys
from offload.client import OffloadClient
from offload.sweep_state import SILENT_HINT
from robotd.errors import WorkerUnavailableError
from tests.offload.conftest import H, W, broker_thread, free_port

pytestmark = pytest.mark.timeout(60)


def _last_try_error(
    tmp_path: Path, endpoints: list[str], key_dir: Path, frame: bytes
) -> WorkerUnavailableError:
    """The error of a sweep whose two tries went to `endpoints` in turn (0.3 s each)."""
    c = OffloadClient(
        endpoints,
        tmp_path / "spool",
        server_public_key=key_dir / "worker.key",
        client_keys=key_dir / "r1.key_secret",
        timeout_s=0.3,
        retries=1,
    )
    try:
        c.start_sweep("s", "localise")
        c.send_frame("s", 0, 0.0, None, frame, W, H)
        with pytest.raises(WorkerUnavailableError) as err:
            c.end_sweep("s", timeout_s=0.3)
        return err.value
    finally:
        c.close()


@pytest.fixture
def key_dir(tmp_path: Path) -> Path:
    keys.init_keys(tmp_path / "keys", ("r1",))
    return tmp_path / "keys"


def test_a_silent_last_try_keeps_no_brokers_answer_of_an_earlier_one(
    tmp_path: Path, key_dir: Path, query_frames: list[tuple[float, bytes]]
) -> None:
    """Try 1 at a broker with no worker, try 2 at a port nothing listens on: the error
    says nothing of the broker (before, its `no_worker` stayed, beside the key question
    of a silent try) and asks whether a worker runs and holds the robot's key."""
    silent = f"tcp://127.0.0.1:{free_port()}"
    with broker_thread(key_dir) as (_, front, _):
        err = _last_try_error(tmp_path, [front, silent], key_dir, query_frames[0][1])
    said = str(err)
    assert (False, True) == ("no worker available" in said, said.endswith(SILENT_HINT)), said


def test_a_last_try_a_broker_answered_asks_nothing_of_the_keys(
    tmp_path: Path, key_dir: Path, query_frames: list[tuple[float, bytes]]
) -> None:
    """Try 1 silent, try 2 at a broker with no worker: the error says what the broker
    said, and no key question (its CURVE handshake succeeded)."""
    silent = f"tcp://127.0.0.1:{free_port()}"
    with broker_thread(key_dir) as (_, front, _):
        err = _last_try_error(tmp_path, [silent, front], key_dir, query_frames[0][1])
    said = str(err)
    assert (True, True, False) == (
        said.endswith(
            f"(broker {front}: no worker available; it said: no offload worker has joined "
            "the pool: start `offload serve --connect` on a worker host)"
        ),
        said == err.reason,
        "key" in said,
    ), said
