"""What every device kind shares: a URL, a safe-to-repeat close(), the context manager,
and the lazy backend registry that maps a URL scheme to the class implementing it."""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from types import TracebackType
from typing import Self
from urllib.parse import parse_qsl, urlsplit

from robotd.errors import HalError, UrlError


class Device(ABC):
    """A device opened from a URL. A context manager; `close()` is safe to call twice."""

    def __init__(self, url: str) -> None:
        self.url = url
        self._closed = False

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @abstractmethod
    def _close(self) -> None: ...


def url_options(url: str) -> dict[str, str]:
    """The query options of `url` (a blank value kept). UrlError naming any option given
    twice: which one a backend took would be a guess."""
    pairs = parse_qsl(urlsplit(url).query, keep_blank_values=True)
    names = [k for k, _ in pairs]
    twice = sorted({k for k in names if names.count(k) > 1})
    if twice:
        raise UrlError(f"option(s) {twice} given more than once in {url!r}")
    return dict(pairs)


def check_no_location(url: str, expected: str) -> None:
    """UrlError where `url` has a host or path (a sim URL takes options only: `sim://demo`
    is not `world=demo`), saying what was `expected`."""
    parts = urlsplit(url)
    if parts.netloc or parts.path not in ("", "/"):
        where = parts.netloc + parts.path
        raise UrlError(f"{where!r} in {url!r} means nothing: options follow ?; expected {expected}")


def load_backend(kind: str, url: str, backends: dict[str, str], examples: str) -> Device:
    """Instantiate the backend `backends[scheme]` ("module:Class", imported only now, so
    one backend's dependencies are never needed by another). UrlError lists `examples`."""
    scheme = urlsplit(url).scheme
    target = backends.get(scheme)
    if target is None:
        raise UrlError(
            f"unknown {kind} URL scheme {scheme!r} in {url!r}: expected one of {examples}"
        )
    module, cls = target.split(":")
    try:
        backend: type[Device] = getattr(importlib.import_module(module), cls)
    except ImportError as err:
        raise HalError(f"{kind} backend {scheme!r} is not available: {err}") from err
    return backend(url)
