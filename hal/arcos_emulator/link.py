"""Byte links the emulator serves on: a pty (a real serial path) or one TCP client.

Both read with a timeout and never block on write (a robot's UART does not wait for a
client that is not listening: what cannot be sent is lost).
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import socket
import termios
import tty
from abc import ABC, abstractmethod

# termios speed constants -> baud
_SPEEDS = {
    getattr(termios, f"B{b}"): b
    for b in (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400)
    if hasattr(termios, f"B{b}")
}


class Link(ABC):
    drops_client_on_disconnect = False

    @abstractmethod
    def read(self, timeout_s: float) -> bytes: ...

    @abstractmethod
    def write(self, data: bytes) -> None: ...

    def client_baud(self) -> int | None:
        """The rate the client set on its end, where a link has one."""
        return None

    def drop_client(self) -> None:  # noqa: B027 (a no-op where the link has no client to drop)
        """Hang up on the current client (TCP only)."""

    def take_hangup(self) -> bool:
        """True once after the client went away by itself."""
        return False

    @abstractmethod
    def close(self) -> None: ...


class PtyLink(Link):
    """A pseudo-terminal: clients open `path` as a serial port. We hold the slave open
    too, so a client closing it does not hang up the master, and so we can read the baud
    rate the client configured (termios settings belong to the tty, not the fd)."""

    def __init__(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)

    def read(self, timeout_s: float) -> bytes:
        r, _, _ = select.select([self._master], [], [], timeout_s)
        if not r:
            return b""
        try:
            return os.read(self._master, 4096)
        except OSError as err:
            if err.errno in (errno.EAGAIN, errno.EIO):
                return b""
            raise

    def write(self, data: bytes) -> None:
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._master, data)

    def client_baud(self) -> int | None:
        try:
            return _SPEEDS.get(termios.tcgetattr(self._slave)[4])
        except termios.error:
            return None

    def close(self) -> None:
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class TcpLink(Link):
    """A listening socket serving one client at a time (later ones are refused while one
    is connected), as MobileSim/AMRISim serve port 8101."""

    drops_client_on_disconnect = True

    def __init__(self, host: str, port: int) -> None:
        self._srv = socket.create_server((host, port), reuse_port=False)
        self._srv.setblocking(False)
        self.address: tuple[str, int] = self._srv.getsockname()[:2]
        self._client: socket.socket | None = None
        self._hung_up = False

    def take_hangup(self) -> bool:
        hung, self._hung_up = self._hung_up, False
        return hung

    def read(self, timeout_s: float) -> bytes:
        socks = [self._srv] + ([self._client] if self._client else [])
        r, _, _ = select.select(socks, [], [], timeout_s)
        out = b""
        if self._srv in r:
            conn, _ = self._srv.accept()
            if self._client is None:
                conn.setblocking(False)
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._client = conn
            else:
                conn.close()
        if self._client is not None and self._client in r:
            try:
                out = self._client.recv(4096)
            except (BlockingIOError, InterruptedError):
                return b""
            except OSError:
                out = b""
            if not out:
                self.drop_client()
                self._hung_up = True
        return out

    def write(self, data: bytes) -> None:
        if self._client is None:
            return
        try:
            self._client.send(data)
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self.drop_client()

    def drop_client(self) -> None:
        if self._client is not None:
            with contextlib.suppress(OSError):
                self._client.close()
            self._client = None

    def close(self) -> None:
        self.drop_client()
        with contextlib.suppress(OSError):
            self._srv.close()
