"""A TCP forwarder for tests: a network between robot and worker that can go silent.

with Proxy(("127.0.0.1", worker_port)) as p:   # p.endpoint: tcp://127.0.0.1:PORT
    p.freeze()   # nothing forwarded or accepted, every socket kept open (a cable pulled)
    p.resume()   # what was held goes on
    p.close()    # every connection closed, nothing listening (the route gone)
    p.accepted_at  # time.monotonic() of each connection accepted, in order
"""

from __future__ import annotations

import contextlib
import selectors
import socket
import threading
import time


class Proxy:
    """Forwards every connection to its port to `upstream` on a thread of its own."""

    def __init__(self, upstream: tuple[str, int]) -> None:
        self.upstream = upstream
        self._listen = socket.create_server(("127.0.0.1", 0))
        self.endpoint = f"tcp://127.0.0.1:{self._listen.getsockname()[1]}"
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._listen, selectors.EVENT_READ)
        self._flowing = threading.Event()
        self._flowing.set()
        self._stop = threading.Event()
        self.accepted_at: list[float] = []
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def freeze(self) -> None:
        self._flowing.clear()

    def resume(self) -> None:
        self._flowing.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self._flowing.wait(0.05):
                continue
            for key, _ in self._sel.select(0.05):
                if not self._flowing.is_set():
                    break  # frozen meanwhile: hold the rest
                if key.fileobj is self._listen:
                    self._accept()
                else:
                    self._forward(key.fileobj, key.data)  # type: ignore[arg-type]
        for key in list(self._sel.get_map().values()):
            with contextlib.suppress(OSError):
                key.fileobj.close()  # type: ignore[union-attr]
        self._sel.close()

    def _accept(self) -> None:
        down, _ = self._listen.accept()
        up = socket.create_connection(self.upstream, timeout=5)
        self.accepted_at.append(time.monotonic())
        for a, b in ((down, up), (up, down)):
            a.setblocking(True)
            self._sel.register(a, selectors.EVENT_READ, b)

    def _forward(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            data = src.recv(65536)
            if data:
                dst.sendall(data)
                return
        except OSError:
            pass
        for s in (src, dst):  # one side closed: close the pair, as a router would
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(s)
            s.close()

    def close(self) -> None:
        """Close every connection and stop listening; safe to call twice."""
        self._stop.set()
        self._flowing.set()
        self._thread.join(5)

    def __enter__(self) -> Proxy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
