"""The control API: newline-delimited JSON over a local Unix socket, plus an event stream.

A request is one JSON object on one line, ``{"cmd": "status"}``; the reply is one line,
``{"ok": true, ...}`` or ``{"ok": false, "error": "...", "code": "bad_request"}`` (the codes:
docs/robotd.md "The control protocol"). A malformed
or oversized line gets an error reply, never a crash. ``{"cmd": "subscribe"}`` turns the
connection into an event stream: the server then writes one event object a line
(``{"event": "decision", ...}``) until the client hangs up.

The socket is chmod 0660 and chgrp'd to the configured group (``robotd``), so only that group
may drive the robot. One thread per connection; the handler must be thread-safe. This is
robotd's side; robotctl's is robotd.control_client.
"""

from __future__ import annotations

import collections
import contextlib
import grp
import json
import os
import queue
import socket
import stat
import threading
import time
from collections.abc import Callable, MutableMapping
from pathlib import Path
from typing import Any, TypeAlias

from robotd.errors import ConfigError, JobError, RobotdError

# structlog.typing.EventDict, spelt out: robotctl must not import structlog (see _log)
EventDict: TypeAlias = MutableMapping[str, Any]

MAX_LINE = 64 * 1024
MAX_CONNECTIONS = 32  # robotctl needs two per command; more means something is leaking


def _log() -> Any:
    # Imported here, not at the top: robotctl uses this module and must start fast (its
    # `stop` is part of the 0.5 s it takes to halt the robot).
    import structlog

    return structlog.get_logger("robotd.control")


Handler = Callable[[dict[str, Any]], dict[str, Any]]


class EventBus:
    """Fan-out of events to subscribers, with a short history for late readers. A slow
    subscriber loses its oldest events rather than slowing the robot down."""

    def __init__(self, history: int = 500, per_subscriber: int = 1000) -> None:
        self._lock = threading.Lock()
        self._subs: list[queue.Queue[dict[str, Any]]] = []
        self._history: collections.deque[dict[str, Any]] = collections.deque(maxlen=history)
        self._per_sub = per_subscriber

    def publish(self, event: str, **fields: Any) -> None:
        item = {"event": event, "time_s": time.time(), **fields}
        with self._lock:
            self._history.append(item)
            subs = list(self._subs)
        for q in subs:
            while True:
                try:
                    q.put_nowait(item)
                    break
                except queue.Full:
                    with contextlib.suppress(queue.Empty):
                        q.get_nowait()

    def subscribe(self) -> queue.Queue[dict[str, Any]]:
        q: queue.Queue[dict[str, Any]] = queue.Queue(maxsize=self._per_sub)
        with self._lock:
            self._subs.append(q)
        return q

    def unsubscribe(self, q: queue.Queue[dict[str, Any]]) -> None:
        with self._lock:
            if q in self._subs:
                self._subs.remove(q)

    def recent(self, limit: int = 100, event: str | None = None) -> list[dict[str, Any]]:
        with self._lock:
            items = [e for e in self._history if event is None or e["event"] == event]
        return items[-limit:]

    @property
    def kept(self) -> tuple[int, bool]:
        """The events the history keeps, of every kind together (frames, decisions and
        log lines share it), and whether older ones were dropped to keep no more."""
        with self._lock:
            return self._history.maxlen or 0, len(self._history) == self._history.maxlen


def bus_log_processor(bus: EventBus) -> Callable[[Any, str, EventDict], EventDict]:
    """A structlog processor copying each log line to the bus (for `robotctl logs`)."""

    def proc(_logger: Any, _name: str, event_dict: EventDict) -> EventDict:
        fields = {k: _jsonable(v) for k, v in event_dict.items() if k != "event"}
        bus.publish("log", message=str(event_dict.get("event", "")), **fields)
        return event_dict

    return proc


def _jsonable(v: Any) -> Any:
    try:
        json.dumps(v)
        return v
    except (TypeError, ValueError):
        return str(v)


class ControlServer:
    """Serves `handler` on the Unix socket `path`. start() binds and returns; close() stops."""

    def __init__(self, path: Path, handler: Handler, bus: EventBus, group: str | None) -> None:
        self.path = Path(path)
        self._handler = handler
        self._bus = bus
        self._group = group
        self._sock: socket.socket | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conns: set[socket.socket] = set()
        self._streaming: set[socket.socket] = set()  # subscribers, drained by close()
        self._conns_lock = threading.Lock()
        self._inode: tuple[int, int] | None = None  # the socket file this server bound

    def check_free(self) -> None:
        """Raise ConfigError when another live process listens on the path (or it is not a
        socket); a stale socket a crash left is removed. start() checks again."""
        _remove_stale(self.path)

    def start(self) -> None:
        """Bind the socket (replacing a stale one a crash left), set 0660 and the group.
        Raises ConfigError when the path is another live process's socket or not a socket,
        the directory cannot be made, or the group cannot be given."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(f"control_socket: cannot make {self.path.parent}: {err}") from err
        _remove_stale(self.path)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        old = os.umask(0o117)  # no window where the socket is world-writable
        try:
            sock.bind(str(self.path))
        except OSError as err:
            sock.close()
            raise ConfigError(f"control_socket: cannot bind {self.path}: {err}") from err
        finally:
            os.umask(old)
        st = os.stat(self.path)
        self._inode = (st.st_dev, st.st_ino)
        os.chmod(self.path, 0o660)
        if self._group:
            try:
                gid = grp.getgrnam(self._group).gr_gid
            except KeyError:
                gid = None
                _log().warning("control_group_missing", group=self._group, socket=str(self.path))
            if gid is not None:
                try:
                    os.chown(self.path, -1, gid)
                except PermissionError as err:
                    raise ConfigError(
                        f"control_group: cannot give {self.path} to group {self._group}: {err}"
                    ) from err
        sock.listen(16)
        sock.settimeout(0.2)  # so close() is seen promptly
        self._sock = sock
        self._thread = threading.Thread(target=self._accept_loop, name="control", daemon=True)
        self._thread.start()

    def _accept_loop(self) -> None:
        assert self._sock is not None
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            with self._conns_lock:
                full = len(self._conns) >= MAX_CONNECTIONS
                if not full:
                    self._conns.add(conn)
            if full:
                with contextlib.suppress(OSError):
                    _send(conn, _error("busy", f"more than {MAX_CONNECTIONS} connections"))
                    conn.close()
                continue
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        conn.settimeout(None)
        reader = conn.makefile("rb")
        try:
            while not self._stop.is_set():
                line = reader.readline(MAX_LINE + 1)
                if not line:
                    return
                if len(line) > MAX_LINE:
                    _send(conn, _error("bad_request", f"request longer than {MAX_LINE} bytes"))
                    return
                try:
                    req = json.loads(line)
                    if not isinstance(req, dict) or not isinstance(req.get("cmd"), str):
                        raise ValueError("a request is a JSON object with a string 'cmd'")
                except ValueError as err:
                    _send(conn, _error("bad_request", f"malformed request: {err}"))
                    continue
                if req["cmd"] == "subscribe":
                    self._stream(conn, req)
                    return
                _send(conn, self._dispatch(req))
        except OSError:
            return
        finally:
            with self._conns_lock:
                self._conns.discard(conn)
            with contextlib.suppress(OSError):
                reader.close()
                conn.close()

    def _dispatch(self, req: dict[str, Any]) -> dict[str, Any]:
        try:
            return {"ok": True, **self._handler(req)}
        except JobError as err:
            return _error(err.code, str(err))  # "no_such_job", "already_ended", "job"
        except (ValueError, TypeError, KeyError) as err:
            return _error("bad_request", str(err))
        except RobotdError as err:
            return _error("failed", str(err))
        except Exception as err:  # a handler bug must not take the control socket down
            _log().exception("control_handler_failed", cmd=req.get("cmd"))
            return _error("internal", f"{type(err).__name__}: {err}")

    def _stream(self, conn: socket.socket, req: dict[str, Any]) -> None:
        q = self._bus.subscribe()
        with self._conns_lock:
            self._streaming.add(conn)
        try:
            _send(conn, {"ok": True, "subscribed": True})
            while True:
                # once stopping, what is queued still goes out (the job_interrupted a
                # shutdown publishes last), then the stream ends
                try:
                    item = q.get(timeout=0.05 if self._stop.is_set() else 0.5)
                except queue.Empty:
                    if self._stop.is_set():
                        return
                    continue
                _send(conn, item)
        finally:
            self._bus.unsubscribe(q)
            with self._conns_lock:
                self._streaming.discard(conn)

    def close(self) -> None:
        self._stop.set()
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
        # subscribers get the events published before the stop (up to a second)
        deadline = time.monotonic() + 1.0
        while self._streaming and time.monotonic() < deadline:
            time.sleep(0.02)
        with self._conns_lock:
            for c in list(self._conns):
                with contextlib.suppress(OSError):
                    c.shutdown(socket.SHUT_RDWR)
        if self._thread is not None:
            self._thread.join(timeout=2)
        # Only the file this server bound: another process may have bound the path since.
        inode, self._inode = self._inode, None
        with contextlib.suppress(OSError):
            st = os.stat(self.path)
            if inode == (st.st_dev, st.st_ino):
                self.path.unlink()


def _remove_stale(path: Path) -> None:
    """Unlink `path` when it is a socket nobody listens on (left by a crash). Raises
    ConfigError when a process listens there (another robotd), or it is not a socket."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    except OSError as err:
        raise ConfigError(f"control_socket: cannot use {path}: {err}") from err
    if not stat.S_ISSOCK(st.st_mode):
        raise ConfigError(f"control_socket: {path} exists and is not a socket; remove it")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    probe.settimeout(1.0)
    try:
        probe.connect(str(path))
    except (ConnectionRefusedError, FileNotFoundError):
        with contextlib.suppress(FileNotFoundError):
            path.unlink()  # stale: nobody listens
        return
    except OSError as err:
        raise ConfigError(f"control_socket: cannot probe {path}: {err}") from err
    finally:
        probe.close()
    raise ConfigError(
        f"control_socket: another process (another robotd?) is listening on {path}; "
        "stop it or give this robotd another control_socket"
    )


def _send(conn: socket.socket, obj: dict[str, Any]) -> None:
    conn.sendall(json.dumps(obj, default=str).encode() + b"\n")


def _error(code: str, message: str) -> dict[str, Any]:
    return {"ok": False, "code": code, "error": message}
