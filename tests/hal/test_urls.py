"""URL parsing for the ARCOS and sim backends: good URLs, and errors that say what is wrong."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from hal.arcos.url import BAUDS, TCP_PORT, parse_arcos_url
from hal.base import open_base
from hal.base.sim import parse_sim_url
from robotd.errors import UrlError


def test_serial_url_auto_baud() -> None:
    """arcos:///dev/ttyS0?baud=auto scans every ARCOS rate on /dev/ttyS0."""
    u = parse_arcos_url("arcos:///dev/ttyS0?baud=auto")
    assert ("/dev/ttyS0", BAUDS, False) == (u.port_url, u.bauds, u.tcp)


def test_tcp_url_default_port() -> None:
    """arcos+tcp://host goes to socket://host:8101."""
    assert "socket://sim.local:8101" == parse_arcos_url("arcos+tcp://sim.local").port_url


def test_the_default_tcp_port_is_told_where_url_forms_are_listed() -> None:
    """`python -m hal check --help` and docs/hal.md's URL table say the port an
    arcos+tcp URL without one dials, and it is the one the parser takes."""
    root = Path(__file__).resolve().parents[2]
    run = subprocess.run(
        [sys.executable, "-m", "hal", "check", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=root,
    )
    rows = [r for r in (root / "docs" / "hal.md").read_text().splitlines() if "| base |" in r]
    tcp_row = next(r for r in rows if "arcos+tcp://" in r)
    assert (0, True, True, f"socket://h:{TCP_PORT}") == (
        run.returncode,
        f"(port {TCP_PORT} if none)" in " ".join(run.stdout.split()),
        f"`arcos+tcp://HOST`, no port, is port {TCP_PORT}" in tcp_row,
        parse_arcos_url("arcos+tcp://h").port_url,
    )


def test_unknown_option_lists_valid_ones() -> None:
    """A misspelt option is an error that lists the valid ones."""
    with pytest.raises(UrlError, match="valid options: baud, switch_baud"):
        parse_arcos_url("arcos:///dev/ttyS0?bau=9600")


def test_non_arcos_baud_refused() -> None:
    """A rate an ARCOS robot cannot run at is refused."""
    with pytest.raises(UrlError, match="one of"):
        parse_arcos_url("arcos:///dev/ttyS0?baud=4800")


def test_tcp_baud_refused() -> None:
    """baud on a TCP URL is an error (it only applies to serial ports)."""
    with pytest.raises(UrlError, match="serial"):
        parse_arcos_url("arcos+tcp://127.0.0.1:8101?baud=9600")


def test_two_slash_serial_url_refused() -> None:
    """arcos://dev/ttyS0 (two slashes) is an error that shows the expected form."""
    with pytest.raises(UrlError, match="three slashes"):
        parse_arcos_url("arcos://dev/ttyS0")


def test_sim_url_defaults() -> None:
    """sim:// alone starts at a heading that is not a multiple of 10, seed 1."""
    o = parse_sim_url("sim://")
    assert (37.0, 1, "demo") == (o["heading"], o["seed"], o["world"])


def test_sim_unknown_option_lists_valid_ones() -> None:
    """A misspelt sim option is an error that lists the valid ones."""
    with pytest.raises(UrlError, match="valid options: world, place"):
        parse_sim_url("sim://?headng=10")


@pytest.mark.parametrize(
    ("url", "words"),
    [
        ("sim://?world=demo&place=nowhere", "has no place 'nowhere'; known: bedroom"),
        ("sim://?world=/nonexistent&place=x", "/nonexistent/world.json: no world manifest"),
    ],
)
def test_a_sim_place_or_world_that_is_not_there_is_refused_when_parsed(
    url: str, words: str
) -> None:
    """A typo in the sim base's place or world fails where the URL is parsed (robotd's
    start and --print-config check it), naming the option and what the world holds, not
    at the first sweep's first frame."""
    with pytest.raises(UrlError, match=re.escape(words)) as err:
        parse_sim_url(url)
    assert "option world or place" in str(err.value)
    assert "kitchen" == parse_sim_url("sim://?world=demo&place=kitchen")["place"]


def test_a_sim_camera_naming_another_robot_is_told_the_bases_name() -> None:
    """The sim camera's robot= must name the sim base's robot=: where it does not, the
    error names the bases there are, not 'start the sim base first'."""
    from hal import sim_pose
    from hal.base.sim import SimBase

    base = SimBase("sim://?robot=walker")
    base.connect(timeout_s=1.0)
    try:
        with pytest.raises(Exception, match=re.escape("sim bases here: 'walker'")):
            sim_pose.lookup("nosuch")
    finally:
        base.close()


def test_unknown_scheme() -> None:
    """An unknown scheme names the supported URL forms."""
    with pytest.raises(UrlError, match=re.escape("arcos+tcp://HOST:8101")):
        open_base("ros://robot")


def test_tcp_switch_baud_refused() -> None:
    """switch_baud on a TCP URL is an error (a socket has no baud rate to switch)."""
    with pytest.raises(UrlError, match=r"switch_baud .* only applies to serial ports"):
        parse_arcos_url("arcos+tcp://127.0.0.1:8101?switch_baud=38400")


def test_tcp_path_refused() -> None:
    """A path on a TCP URL is an error, not silently ignored."""
    with pytest.raises(UrlError, match="means nothing over TCP"):
        parse_arcos_url("arcos+tcp://127.0.0.1:8101/dev/ttyS0")


@pytest.mark.parametrize("url", ["sim://demo?place=kitchen", "sim:///kitchen?robot=sim"])
def test_sim_host_or_path_refused_by_base_and_camera(url: str) -> None:
    """A host or path on a sim URL (sim://demo, meant as world=demo) is an error naming
    it, for the base and the camera alike, not silently the default world."""
    from hal.base import check_base_url
    from hal.camera import check_camera_url

    said = []
    for check in (check_base_url, check_camera_url):
        with pytest.raises(UrlError) as err:
            check(url.replace("robot=sim", "") if check is check_base_url else url)
        said.append("means nothing: options follow ?" in str(err.value))
    assert [True, True] == said


def test_repeated_option_refused() -> None:
    """An option given twice is an error naming it (not "the last one wins")."""
    with pytest.raises(UrlError, match=r"\['baud'\] given more than once"):
        parse_arcos_url("arcos:///dev/ttyS0?baud=9600&baud=38400")


def test_pulse_beyond_quarter_watchdog_refused() -> None:
    """pulse_ms over 500 (a quarter of the 2 s watchdog) is refused."""
    with pytest.raises(UrlError, match=r"pulse_ms=1900 .* within 20\.\.500"):
        parse_arcos_url("arcos:///dev/ttyS0?pulse_ms=1900")


@pytest.mark.parametrize(
    ("url", "words"),
    [
        ("v4l2:///dev/video0?exposure=fast", "exposure"),
        ("v4l2:///dev/video0?width=-640", "width=-640"),
        ("v4l2:///dev/video0?fps=0", "fps=0"),
        ("file:///tmp/x.avi?loop=maybe", "loop='maybe'"),
        ("v4l2:///dev/video0?width=640&width=320", "more than once"),
    ],
)
def test_bad_camera_option_refused_by_check(url: str, words: str) -> None:
    """check_camera_url refuses a camera option open() could not use, naming it."""
    from hal.camera import check_camera_url

    with pytest.raises(UrlError, match=re.escape(words)):
        check_camera_url(url)
