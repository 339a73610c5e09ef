"""The client after close(): each call that would talk to the worker says the client is
closed, and spools nothing."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from offload.client import OffloadClient
from robotd.errors import OffloadError
from tests.offload.conftest import H, W, fake_worker

IMAGE = b"\xff\xd8 a frame's bytes (the worker here never reads them)"

# each call, and what its error says it cannot do
CALLS: dict[str, tuple[Callable[[OffloadClient], object], str]] = {
    "start_sweep": (lambda c: c.start_sweep("t", "localise"), "start sweep t"),
    "send_frame": (lambda c: c.send_frame("s", 1, 0, None, IMAGE, W, H), "send frame 1 of sweep s"),
    "decisions": (lambda c: c.decisions(timeout_s=0.1), "wait for decisions"),
    "decision_for": (lambda c: c.decision_for("s", 0, 0.1), "wait for frame 0 of sweep s"),
    "end_sweep": (lambda c: c.end_sweep("s", timeout_s=0.1), "end sweep s"),
    "resume": (lambda c: c.resume("s"), "resume sweep s"),
    "ping": (lambda c: c.ping(timeout_s=0.1), "ping"),
}


def _spooled(spool: Path) -> list[str]:
    return sorted(str(p.relative_to(spool)) for p in spool.rglob("*"))


@pytest.mark.parametrize("call", sorted(CALLS))
def test_a_call_after_close_says_the_client_is_closed(tmp_path: Path, call: str) -> None:
    """A sweep under way, the client closed: the next call raises OffloadError saying the
    client is closed (not an AssertionError from its gone socket at the first send, the
    frame spooled by then), and the spool is as close() left it."""
    spool = tmp_path / "spool"
    fn, what = CALLS[call]
    with fake_worker(lambda parts: None) as ep:
        client = OffloadClient([ep], spool, insecure=True, timeout_s=1.0)
        client.start_sweep("s", "localise")
        client.send_frame("s", 0, 0.0, None, IMAGE, W, H)
        client.close()
        before = _spooled(spool)
        with pytest.raises(OffloadError) as err:
            fn(client)
    want = (
        f"offload client closed: cannot {what}; make a new OffloadClient (the sweeps spooled"
        " stay, and resume there)"
    )
    assert (want, before) == (str(err.value), _spooled(spool))
