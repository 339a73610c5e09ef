"""robotctl's side of the control API (robotd.control): one connection to robotd's socket.

`ControlClient` sends a request as one JSON line and reads the one-line reply, or, once
subscribed, the event stream, every receive bounded by a timeout. When robotd cannot be
reached the ConnectionError says why in words a user can act on (`_connect_failure`): not
listening, a group to join, a folder on the path that is a file. Not listening is a
`NotListeningError`, which `robotctl wait` waits out (robotd restarting) and the other
commands do not.
"""

from __future__ import annotations

import contextlib
import grp
import json
import os
import socket
import stat
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

from robotd.control import MAX_LINE


class NotListeningError(ConnectionError):
    """Nothing listens on the socket (no socket there, or none accepting): robotd is not
    running, or not yet, as while systemd restarts it."""


def _not_a_socket(path: Path) -> str | None:
    """Why robotd is not listening on `path`, where it is there but not a socket (connecting
    to a file says only "Connection refused"); None where it is a socket, or absent."""
    try:
        mode = path.stat().st_mode
    except OSError:
        return None
    if stat.S_ISSOCK(mode):
        return None
    what = "a folder, not" if stat.S_ISDIR(mode) else "a file, not" if stat.S_ISREG(mode) else "not"
    return f"robotd is not listening on {path}: it is {what} a socket (is --socket right?)"


def _connect_failure(path: Path, err: OSError) -> str:
    """Why robotctl cannot reach robotd at `path`, in words a user can act on."""
    if isinstance(err, (FileNotFoundError, ConnectionRefusedError)):
        # where to look: robotctl's own `logs` asks robotd, so it cannot say why not
        return (
            f"robotd is not listening on {path}: {err.strerror or err} (is it running?"
            " `systemctl status robotd` and `journalctl -u robotd -n 20` say why not)"
        )
    if isinstance(err, PermissionError):
        group = "robotd"
        for p in (path, path.parent):  # the socket, or the folder that keeps us out
            try:
                group = grp.getgrgid(os.stat(p).st_gid).gr_name
                break
            except (OSError, KeyError):
                continue
        return f"permission denied on {path}: join group {group} (docs/robotd.md)"
    if isinstance(err, NotADirectoryError):
        return f"robotd is not listening on {path}: a folder on that path is a file"
    return f"cannot reach robotd at {path}: {err.strerror or err}"


class ControlClient:
    """robotctl's side: one connection, bounded receives. Raises ConnectionError when robotd
    is not listening or hangs up, TimeoutError when it does not answer within `timeout_s`."""

    def __init__(self, path: Path, timeout_s: float = 5.0) -> None:
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        self._sock.settimeout(timeout_s)
        self._timeout_s = timeout_s
        try:
            self._sock.connect(str(path))
        except OSError as err:
            self._sock.close()
            wrong = _not_a_socket(Path(path))
            if wrong is None and isinstance(err, (FileNotFoundError, ConnectionRefusedError)):
                raise NotListeningError(_connect_failure(Path(path), err)) from None
            raise ConnectionError(wrong or _connect_failure(Path(path), err)) from None
        self._buf = b""
        self._subscribed = False

    def request(self, req: dict[str, Any]) -> dict[str, Any]:
        try:
            self._sock.sendall(json.dumps(req).encode() + b"\n")
        except OSError as err:
            # as a plain ConnectionError: robotctl tells its own stdout's broken pipe apart
            raise ConnectionError(f"robotd closed the control connection: {err}") from None
        line = self._read_line(self._timeout_s)
        if line is None:
            raise TimeoutError(f"no reply to {req.get('cmd')!r} within {self._timeout_s} s")
        return line

    def _read_line(self, timeout_s: float) -> dict[str, Any] | None:
        """The next line as JSON, or None when none completes within `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._sock.settimeout(left)
            try:
                chunk = self._sock.recv(65536)
            except TimeoutError:
                return None
            except OSError as err:
                raise ConnectionError(f"robotd closed the control connection: {err}") from None
            if not chunk:
                raise ConnectionError("robotd closed the control connection")
            self._buf += chunk
            if len(self._buf) > 16 * MAX_LINE and b"\n" not in self._buf:
                raise ConnectionError("robotd sent an over-long line")
        line, self._buf = self._buf.split(b"\n", 1)
        return cast(dict[str, Any], json.loads(line))  # robotd writes one object a line

    def subscribe(self) -> None:
        """Turn this connection into an event stream (events are queued from now on)."""
        reply = self.request({"cmd": "subscribe"})
        if not reply.get("ok"):
            raise ConnectionError(f"robotd refused the subscription: {reply.get('error')}")
        self._subscribed = True

    def events(self, timeout_s: float) -> Iterator[dict[str, Any] | None]:
        """Yield events (subscribing first if needed); yields None when none came within
        `timeout_s`, so the caller can check its own deadline."""
        if not self._subscribed:
            self.subscribe()
        while True:
            yield self._read_line(timeout_s)

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._sock.close()

    def __enter__(self) -> ControlClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
