"""sd_notify: datagrams to $NOTIFY_SOCKET, a no-op outside systemd."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from robotd.notify import Notifier, watchdog_interval_s


@pytest.fixture
def listener(tmp_path: Path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(tmp_path / "notify.sock"))
    s.settimeout(2.0)
    yield s
    s.close()


def test_ready_is_sent(tmp_path: Path, listener: socket.socket) -> None:
    """ready() sends READY=1 with the status line."""
    n = Notifier(str(tmp_path / "notify.sock"))
    n.ready("listening")
    assert b"READY=1\nSTATUS=listening" == listener.recv(4096)


def test_watchdog_and_stopping(tmp_path: Path, listener: socket.socket) -> None:
    """watchdog() and stopping() send their keywords."""
    n = Notifier(str(tmp_path / "notify.sock"))
    n.watchdog()
    n.stopping()
    assert [b"WATCHDOG=1", b"STOPPING=1"] == [listener.recv(4096), listener.recv(4096)]


def test_no_socket_is_a_no_op(monkeypatch: pytest.MonkeyPatch) -> None:
    """Outside systemd nothing is sent and nothing raises."""
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert False is Notifier().ready()


def test_watchdog_interval_is_half_of_watchdog_usec(monkeypatch: pytest.MonkeyPatch) -> None:
    """With WatchdogSec=30 robotd pings every 15 s."""
    monkeypatch.setenv("WATCHDOG_USEC", "30000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    assert 15.0 == watchdog_interval_s()


def test_heartbeat_pings_while_the_loop_ticks(tmp_path: Path, listener: socket.socket) -> None:
    """The heartbeat thread sends WATCHDOG=1 while the loop keeps calling it."""
    from robotd.notify import Heartbeat

    hb = Heartbeat(Notifier(str(tmp_path / "notify.sock")), 0.05)
    try:
        hb()
        assert b"WATCHDOG=1" == listener.recv(4096)
    finally:
        hb.close()


def test_heartbeat_goes_quiet_when_the_loop_wedges(tmp_path: Path, listener: socket.socket) -> None:
    """Without calls for 2 intervals the pings stop, so systemd's watchdog fires."""
    import time

    from robotd.notify import Heartbeat

    hb = Heartbeat(Notifier(str(tmp_path / "notify.sock")), 0.05)
    time.sleep(0.3)  # the loop "wedges": no calls
    listener.settimeout(0.01)
    while True:  # drain the pings sent while it was still alive
        try:
            listener.recv(4096)
        except TimeoutError:
            break
    listener.settimeout(0.3)
    try:
        with pytest.raises(TimeoutError):
            listener.recv(4096)
    finally:
        hb.close()
