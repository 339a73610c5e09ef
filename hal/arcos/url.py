"""Parse ``arcos://`` and ``arcos+tcp://`` URLs into driver settings (pure, no I/O).

    arcos:///dev/ttyS0?baud=auto&switch_baud=38400
    arcos+tcp://127.0.0.1:8101?pulse_ms=300
    arcos+tcp://HOST              port 8101 (TCP_PORT: MobileSim's and AMRISim's)

Options (all optional): baud (auto, or one of 9600 19200 38400 57600 115200; serial only),
switch_baud (serial only: ask the robot to change to this rate after connecting, when its
CONFIG says it can), pulse_ms (keep-alive period, default 300, at most 500: a quarter of
the firmware's 2 s watchdog), link_timeout_ms (no SIP for this
long means the link is lost, default 1000), sync_timeout_ms (wait per handshake reply,
default 500), rot_vel (SETRV deg/s sent at connect), rot_accel (SETRA deg/s^2),
reconnect (1 or 0, default 1). An option given twice, or one that cannot apply (a path
or switch_baud on arcos+tcp), is an error rather than silently ignored.
"""

from __future__ import annotations

from dataclasses import dataclass
from urllib.parse import urlsplit

from hal.device import url_options
from robotd.errors import UrlError

BAUDS = (9600, 19200, 38400, 57600, 115200)
# the port arcos+tcp://HOST means: the one MobileSim and AMRISim serve their robot on
TCP_PORT = 8101
TCP_FORM = f"arcos+tcp://HOST[:PORT] (port {TCP_PORT} if none)"
FORMAT = "arcos:///dev/ttyS0?baud=auto or arcos+tcp://HOST:8101"
OPTIONS = (
    "baud", "switch_baud", "pulse_ms", "link_timeout_ms", "sync_timeout_ms", "rot_vel",
    "rot_accel", "reconnect",
)  # fmt: skip


@dataclass(frozen=True)
class ArcosUrl:
    url: str
    port_url: str  # what serial_for_url opens: a device path or socket://HOST:PORT
    where: str  # for messages: "/dev/ttyS0" or "127.0.0.1:8101"
    tcp: bool
    bauds: tuple[int, ...]
    switch_baud: int | None = None
    pulse_ms: int = 300
    link_timeout_ms: int = 1000
    sync_timeout_ms: int = 500
    rot_vel: int | None = None
    rot_accel: int | None = None
    reconnect: bool = True


def _int(name: str, text: str, url: str, lo: int, hi: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise UrlError(f"option {name}={text!r} in {url!r} is not an integer") from None
    if not lo <= value <= hi:
        raise UrlError(f"option {name}={value} in {url!r} must be within {lo}..{hi}")
    return value


def _baud(name: str, text: str, url: str) -> int:
    value = _int(name, text, url, 1, 10_000_000)
    if value not in BAUDS:
        raise UrlError(f"option {name}={value} in {url!r}: an ARCOS robot runs at one of {BAUDS}")
    return value


def parse_arcos_url(url: str) -> ArcosUrl:
    """Settings from `url`. Raises UrlError naming the bad part and the expected format."""
    parts = urlsplit(url)
    if parts.scheme not in ("arcos", "arcos+tcp"):
        raise UrlError(f"not an ARCOS URL: {url!r}; expected {FORMAT}")
    opts = url_options(url)
    unknown = sorted(set(opts) - set(OPTIONS))
    if unknown:
        raise UrlError(
            f"unknown option(s) {unknown} in {url!r}; valid options: {', '.join(OPTIONS)}"
        )
    tcp = parts.scheme == "arcos+tcp"
    if tcp:
        if not parts.hostname:
            raise UrlError(f"no host in {url!r}; expected arcos+tcp://HOST:8101")
        try:
            port = parts.port or TCP_PORT
        except ValueError:
            raise UrlError(f"bad port in {url!r}; expected arcos+tcp://HOST:8101") from None
        where = f"{parts.hostname}:{port}"
        port_url = f"socket://{where}"
        for name in ("baud", "switch_baud"):
            if name in opts:
                raise UrlError(
                    f"option {name} in {url!r} only applies to serial ports (arcos:///dev/...)"
                )
        if parts.path not in ("", "/"):
            raise UrlError(
                f"a path ({parts.path!r}) in {url!r} means nothing over TCP; "
                "expected arcos+tcp://HOST:8101 (a serial port is arcos:///dev/...)"
            )
    else:
        if parts.netloc or not parts.path:
            raise UrlError(f"bad serial port in {url!r}; expected {FORMAT} (three slashes)")
        where = port_url = parts.path
    baud_text = opts.get("baud", "auto")
    bauds = BAUDS if baud_text == "auto" else (_baud("baud", baud_text, url),)
    kw: dict[str, object] = {}
    if "switch_baud" in opts:
        kw["switch_baud"] = _baud("switch_baud", opts["switch_baud"], url)
    for name, lo, hi in (("pulse_ms", 20, 500), ("link_timeout_ms", 200, 60_000),
                         ("sync_timeout_ms", 50, 10_000), ("rot_vel", 1, 500),
                         ("rot_accel", 1, 2000)):  # fmt: skip
        if name in opts:
            kw[name] = _int(name, opts[name], url, lo, hi)
    if "reconnect" in opts:
        kw["reconnect"] = _int("reconnect", opts["reconnect"], url, 0, 1) == 1
    return ArcosUrl(url=url, port_url=port_url, where=where, tcp=tcp, bauds=bauds, **kw)  # type: ignore[arg-type]
