"""offload.linkcheck's two kinds a real worker does not give on loopback: an endpoint that
completes the handshake and never answers the hello (`no_welcome`: a worker stuck), and
one that refuses the hello (`refused`: another protocol version). Each is a real ZeroMQ
ROUTER socket in a thread, speaking the wire protocol as a worker would."""

from __future__ import annotations

import time

from offload.codec import pack
from offload.linkcheck import check_link
from offload.protocol import Error
from tests.offload.conftest import fake_worker


def test_a_worker_that_never_answers_the_hello_is_no_welcome() -> None:
    """The handshake done (HANDSHAKE_SUCCEEDED), no answer within the timeout: a worker
    stuck, said so with the endpoint and the seconds waited."""
    with fake_worker(lambda parts: None) as ep:
        report = check_link(ep, 1.0, insecure=True)
    assert (False, "no_welcome") == (report.ok, report.kind), report
    assert "HANDSHAKE_SUCCEEDED" in report.events
    assert f"{ep} took the connection but did not answer hello within 1 s" in (report.error or "")


def test_a_worker_that_refuses_the_hello_is_refused_with_its_words() -> None:
    """A worker of another protocol version answers the hello `bad_version`: `refused`, at
    once, the worker's name and both versions in the report (the worker's as it says)."""
    said = Error(code="bad_version", message="this worker speaks protocol 9", worker="old")
    with fake_worker(lambda parts: pack(said)) as ep:
        t0 = time.monotonic()
        report = check_link(ep, 5.0, insecure=True)
        took_s = time.monotonic() - t0
    assert (False, "refused", True) == (report.ok, report.kind, took_s < 2.5), (report, took_s)
    assert (
        "worker old refused: protocol version 9 (this robotd speaks 2): upgrade robotd and the"
        " workers together (docs/offload.md, Upgrading)"
    ) == report.error
