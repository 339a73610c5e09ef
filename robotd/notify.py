"""sd_notify(3) without a dependency: one datagram to $NOTIFY_SOCKET per notification.

Under ``Type=notify`` robotd sends READY=1 once it listens, WATCHDOG=1 from its loop (at half of
``WatchdogSec``), STATUS=... lines and STOPPING=1 on shutdown. Outside systemd (no
NOTIFY_SOCKET) every call is a no-op, so tests and terminals need nothing.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    """Sends notifications to systemd; silently does nothing when not under systemd."""

    def __init__(self, address: str | None = None) -> None:
        addr = address if address is not None else os.environ.get("NOTIFY_SOCKET", "")
        # A leading '@' names a socket in the abstract namespace.
        self._addr = "\0" + addr[1:] if addr.startswith("@") else addr
        self._sock: socket.socket | None = None
        if self._addr:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)

    def notify(self, *lines: str) -> bool:
        """Send `lines` (e.g. "READY=1") in one datagram. Returns False when not sent;
        never raises, because losing a status line must not stop the robot."""
        if self._sock is None:
            return False
        try:
            self._sock.sendto("\n".join(lines).encode(), self._addr)
        except OSError:
            return False
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def watchdog_interval_s(override_s: float = 0.0) -> float | None:
    """How often to send WATCHDOG=1: half of `override_s`, else of $WATCHDOG_USEC (when
    $WATCHDOG_PID is unset or ours), else None (no watchdog)."""
    if override_s > 0:
        return override_s / 2
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec or (pid and pid != str(os.getpid())):
        return None
    try:
        return int(usec) / 1e6 / 2
    except ValueError:
        return None


class Heartbeat:
    """Sends WATCHDOG=1 every `interval_s` from a thread, but only while the loop is alive:
    it must call the heartbeat at least every 2 x `interval_s`, or announce a longer wait
    (`heartbeat(grace_s=...)`, e.g. for a worker storing a visit). A wedged loop stops the
    pings, and systemd restarts robotd."""

    def __init__(self, notifier: Notifier, interval_s: float | None) -> None:
        import threading

        self._n = notifier
        self._interval = interval_s
        self._alive_until = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if interval_s is not None:
            self()
            self._thread = threading.Thread(target=self._run, name="watchdog", daemon=True)
            self._thread.start()

    def __call__(self, grace_s: float = 0.0) -> None:
        import time

        if self._interval is not None:
            now = time.monotonic()
            self._alive_until = max(self._alive_until, now + 2 * self._interval, now + grace_s)

    def _run(self) -> None:
        import time

        assert self._interval is not None
        while not self._stop.wait(self._interval):
            if time.monotonic() < self._alive_until:
                self._n.watchdog()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
