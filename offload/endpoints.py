"""ZeroMQ endpoints as robotd's settings and the worker's and broker's flags take them:
one rule, in a module that imports nothing heavy (robotd's settings load it on the
robot's PC without ZeroMQ's sockets or OpenCV)."""

from __future__ import annotations

from urllib.parse import urlsplit

from robotd.errors import UrlError


def endpoint_form(bind: bool) -> str:
    """The endpoints `check_endpoint` takes, as its errors say them."""
    port = "PORT 1-65535, or * for any free one" if bind else "PORT 1-65535"
    return f"tcp://HOST:PORT ({port}) or ipc://PATH"


def check_endpoint(url: str, bind: bool) -> str:
    """`url`, where it is an endpoint to bind (`bind`) or connect to: tcp://HOST:PORT with
    PORT 1-65535 (or * to bind any free port), ipc://PATH or inproc://NAME. Raises
    UrlError (a ValueError) naming it and the expected form otherwise: ZeroMQ itself
    binds port 99999 as 34463 without a word, and says only "Invalid argument", with a
    traceback, where a client connects to a URL without a port."""
    scheme, sep, rest = url.partition("://")
    if sep and rest and scheme in ("ipc", "inproc"):
        return url
    if not (sep and scheme == "tcp"):
        raise UrlError(f"endpoint {url!r} is not one; expected {endpoint_form(bind)}")
    parts = urlsplit(url)
    host, colon, port = parts.netloc.rpartition(":")
    if not (colon and host) or parts.path or parts.query or parts.fragment:
        raise UrlError(f"endpoint {url!r}: no HOST:PORT; expected {endpoint_form(bind)}")
    if port == "*" and bind:
        return url
    if not (port.isdigit() and 1 <= int(port) <= 65535):
        raise UrlError(
            f"endpoint {url!r}: port {port or '(none)'} is not 1-65535; expected "
            + endpoint_form(bind)
        )
    return url
