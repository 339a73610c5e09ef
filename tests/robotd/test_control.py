"""The control socket: replies, errors for malformed requests, permissions, event stream."""

from __future__ import annotations

import json
import os
import socket
import stat
from pathlib import Path
from typing import Any

import pytest

from robotd.control import ControlServer, EventBus
from robotd.control_client import ControlClient
from robotd.errors import JobError


def _handler(req: dict[str, Any]) -> dict[str, Any]:
    if req["cmd"] == "echo":
        return {"echo": req.get("x")}
    if req["cmd"] == "job":
        raise JobError("no job with id 9")
    raise ValueError(f"unknown command {req['cmd']!r}")


@pytest.fixture
def server(tmp_path: Path) -> tuple[ControlServer, EventBus]:
    bus = EventBus()
    srv = ControlServer(tmp_path / "run" / "control.sock", _handler, bus, group=None)
    srv.start()
    yield srv, bus
    srv.close()


def _raw(path: Path, data: bytes) -> dict[str, Any]:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5)
        s.connect(str(path))
        s.sendall(data)
        return json.loads(s.makefile("rb").readline())


def test_request_gets_reply(server: tuple[ControlServer, EventBus]) -> None:
    """A well-formed request gets the handler's answer with ok true."""
    with ControlClient(server[0].path) as c:
        assert {"ok": True, "echo": 3} == c.request({"cmd": "echo", "x": 3})


def test_malformed_json_gets_error_reply(server: tuple[ControlServer, EventBus]) -> None:
    """Garbage on the socket gets a bad_request reply, not a crash."""
    assert "bad_request" == _raw(server[0].path, b"{not json\n")["code"]


def test_request_without_cmd_gets_error_reply(server: tuple[ControlServer, EventBus]) -> None:
    """A JSON object without 'cmd' is a bad_request."""
    assert "bad_request" == _raw(server[0].path, b'{"x": 1}\n')["code"]


def test_oversized_request_gets_error_reply(server: tuple[ControlServer, EventBus]) -> None:
    """A request line over the limit is refused."""
    assert "bad_request" == _raw(server[0].path, b"x" * 70000 + b"\n")["code"]


def test_server_survives_garbage(server: tuple[ControlServer, EventBus]) -> None:
    """After a malformed request the server still answers."""
    _raw(server[0].path, b"\xff\xfe\n")
    with ControlClient(server[0].path) as c:
        assert True is c.request({"cmd": "echo"})["ok"]


def test_job_error_has_its_code(server: tuple[ControlServer, EventBus]) -> None:
    """A JobError from the handler is reported with code 'job'."""
    with ControlClient(server[0].path) as c:
        assert "job" == c.request({"cmd": "job"})["code"]


def test_socket_is_group_only(server: tuple[ControlServer, EventBus]) -> None:
    """The socket is mode 0660: no access for others."""
    assert 0o660 == stat.S_IMODE(os.stat(server[0].path).st_mode)


def test_group_is_applied(tmp_path: Path) -> None:
    """The socket belongs to the configured group."""
    import grp

    group = grp.getgrgid(os.getgid()).gr_name
    srv = ControlServer(tmp_path / "c.sock", _handler, EventBus(), group=group)
    srv.start()
    try:
        assert os.getgid() == os.stat(srv.path).st_gid
    finally:
        srv.close()


def test_event_stream_delivers_events(server: tuple[ControlServer, EventBus]) -> None:
    """A subscriber receives events published after it subscribed."""
    srv, bus = server
    with ControlClient(srv.path) as c:
        c.subscribe()
        bus.publish("decision", seq=4)
        ev = next(e for e in c.events(timeout_s=2.0) if e is not None)
    assert ("decision", 4) == (ev["event"], ev["seq"])


def test_client_reports_missing_daemon(tmp_path: Path) -> None:
    """Connecting to no daemon is a ConnectionError."""
    with pytest.raises(ConnectionError):
        ControlClient(tmp_path / "none.sock")


def test_robotctl_exit_code_when_unreachable(tmp_path: Path) -> None:
    """robotctl exits 3 when robotd is not listening."""
    from robotd.robotctl import main

    assert 3 == main(["status", "--socket", str(tmp_path / "none.sock")])


def test_robotctl_json_flag_before_the_command(tmp_path: Path) -> None:
    """`robotctl --json status` and `robotctl status --json` both mean JSON."""
    from robotd.robotctl import build_parser

    a = build_parser().parse_args(["--json", "status"])
    b = build_parser().parse_args(["status", "--json", "--socket", "/x"])
    assert (True, True, "/x") == (a.json, b.json, b.socket)
