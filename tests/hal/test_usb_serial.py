"""A Pioneer on a USB-serial adapter (tests.hal.usb_rig): a port that is not there names
the ports that are and the by-id path, a replug under another name is survived through
by-id, a port held or refused says which and what to do, late SIPs wait for the connect
timeout, and `hal check` refuses an --out it cannot write before the robot moves."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import serial

from hal.arcos import Cmd
from hal.base import Base, open_base, serial_ports, wait_until
from robotd.errors import DeviceBusyError, DeviceNotFoundError, HalTimeoutError
from tests.hal.conftest import fast_options
from tests.hal.usb_rig import BY_ID_NAME, UsbLink, UsbRobot

ROOT = Path(__file__).resolve().parents[2]
NOBODY = 65534


@pytest.fixture
def usb(tmp_path: Path) -> Iterator[tuple[UsbRobot, UsbLink]]:
    """A robot on an adapter plugged in as tmp_path/ttyUSB0 (by-id: tmp_path/by-id/...)."""
    emu = UsbRobot(fast_options())
    link = emu.start_usb(tmp_path)
    yield emu, link
    emu.stop()


def test_a_missing_port_names_the_ports_present_and_the_by_id_path(  # type: ignore[no-untyped-def]
    usb, make_base, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Opening ttyUSB1 while the adapter is ttyUSB0 fails naming its by-id link, where it
    points, and the URL to use."""
    _, link = usb
    monkeypatch.setattr(serial_ports, "BY_ID_DIR", tmp_path / "by-id")
    base = make_base(f"arcos://{tmp_path / 'ttyUSB1'}?baud=9600")
    with pytest.raises(DeviceNotFoundError) as got:
        base.connect(timeout_s=2)
    by_id = tmp_path / "by-id" / BY_ID_NAME
    msg = str(got.value)
    assert (True, True) == (
        msg.startswith(f"no serial port {tmp_path / 'ttyUSB1'} (present: {by_id} -> "
                       f"{link.cur.path}"),
        msg.endswith(f"; on a USB-serial adapter use its stable name: arcos://{by_id}?baud=auto)"),
    ), msg  # fmt: skip


def test_a_missing_port_with_none_present_says_so(make_base, tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """With no by-id folder (no adapter plugged in), the error says no port is present
    and points at the USB section of docs/hal.md."""
    from serial.tools import list_ports

    if list_ports.comports():
        pytest.skip("this machine has serial ports, so 'none present' cannot be shown")
    monkeypatch.setattr(serial_ports, "BY_ID_DIR", tmp_path / "none")
    base = make_base(f"arcos://{tmp_path / 'ttyUSB0'}?baud=9600")
    with pytest.raises(DeviceNotFoundError, match=r"no serial port is present at all .* brltty"):
        base.connect(timeout_s=2)


def _reconnecting(path: Path, make_base: Callable[[str], Base]) -> Base:
    base = make_base(f"arcos://{path}?baud=9600&link_timeout_ms=400")
    base.connect(timeout_s=5)
    return base


def test_a_replug_under_another_name_is_survived_through_by_id(usb, make_base) -> None:  # type: ignore[no-untyped-def]
    """Unplugged and back as ttyUSB1: a base opened by its by-id link is up again and turns."""
    _, link = usb
    base = _reconnecting(link.by_id, make_base)
    link.unplug()
    assert wait_until(lambda: base.link_down() is not None, 3.0)
    link.plug("ttyUSB1")
    assert wait_until(lambda: base.link_down() is None, 5.0), base.link_down()
    base.rotate_by(10, timeout_s=5)


def test_a_replug_under_another_name_is_lost_to_a_fixed_path(  # type: ignore[no-untyped-def]
    usb, make_base, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Unplugged and back as ttyUSB1: a base opened as ttyUSB0 stays down, saying the port
    is gone and which are there, by-id link first."""
    _, link = usb
    monkeypatch.setattr(serial_ports, "BY_ID_DIR", link.by_id.parent)
    base = _reconnecting(link.path, make_base)
    old = link.path
    link.unplug()
    link.plug("ttyUSB1")
    assert wait_until(lambda: "no serial port" in (base.link_down() or ""), 5.0)
    time.sleep(1.0)  # a second reconnect try or more: still down
    assert f"is down (reconnecting): no serial port {old} (present: {link.by_id} -> " in (
        base.link_down() or ""
    ), base.link_down()


def test_a_port_held_by_another_process_says_who_to_ask(usb, make_base) -> None:  # type: ignore[no-untyped-def]
    """A port another driver holds (pyserial's exclusive lock) fails as busy, naming
    `systemctl stop robotd` and `fuser -v PORT`, not the dialout group."""
    _, link = usb
    holder = serial.serial_for_url(str(link.path), baudrate=9600, exclusive=True)
    try:
        base = make_base(f"arcos://{link.path}?baud=9600")
        with pytest.raises(DeviceBusyError) as got:
            base.connect(timeout_s=2)
    finally:
        holder.close()
    msg = str(got.value)
    assert (True, True, False) == (
        f"serial port {link.path} is held by another process: `sudo systemctl stop robotd`" in msg,
        f"`fuser -v {link.path}`" in msg,
        "dialout" in msg,
    ), msg


_OPEN_AS_OTHER = """
import sys
from hal.base import open_base
from robotd.errors import DeviceBusyError
try:
    open_base(sys.argv[1]).connect(timeout_s=2)
except DeviceBusyError as err:
    print(type(err).__name__, err)
"""


def _connect_as(uid: int, url: str) -> str:
    """connect() to `url` in a child running as `uid` with no other group: what it raised.
    setpriv, as subprocess's user= cannot run this interpreter here (under /root, 0700)."""
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        pytest.skip(
            "root cannot be refused a port, and setpriv (util-linux) to be nobody is missing"
        )
    res = subprocess.run(
        [setpriv, f"--reuid={uid}", f"--regid={uid}", "--clear-groups",
         sys.executable, "-c", _OPEN_AS_OTHER, url],
        capture_output=True, text=True, timeout=30, cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    if "ModuleNotFoundError" in res.stderr:  # a checkout in a 0700 folder (mktemp -d)
        pytest.skip(f"nobody cannot read the checkout at {ROOT}: no child as another user")
    return res.stdout.strip() or res.stderr


def _refused(url: str) -> str:
    """What connect() says for a node this user may not open: in-process for a user
    other than root (whom no mode refuses), else in a child as nobody."""
    if os.geteuid() != 0:
        with open_base(url) as base, pytest.raises(DeviceBusyError) as got:
            base.connect(timeout_s=2)
        return f"DeviceBusyError {got.value}"
    return _connect_as(NOBODY, url)


def test_a_port_outside_the_users_groups_names_user_group_and_usermod(usb) -> None:  # type: ignore[no-untyped-def]
    """A node crw-rw---- of group dialout that the user is not in: the error names the
    user and the group and says `sudo usermod -aG dialout USER`, then log in again."""
    import grp
    import pwd

    _, link = usb
    node = link.cur.path  # the pty itself: nobody may not enter tmp_path, where the symlink is
    if os.geteuid() == 0:
        os.chown(node, 0, grp.getgrnam("dialout").gr_gid)
        user = pwd.getpwuid(NOBODY).pw_name
    elif grp.getgrgid(os.stat(node).st_gid).gr_gid in os.getgroups():
        pytest.skip("the test user is in the pty's group: no group to be left out of")
    else:
        user = pwd.getpwuid(os.geteuid()).pw_name
    os.chmod(node, 0o660)
    group = grp.getgrgid(os.stat(node).st_gid).gr_name
    got = _refused(f"arcos://{node}?baud=9600")
    assert (
        f"DeviceBusyError serial port {node} refused: {user} is not in the {group} group "
        f"that owns it (crw-rw----): `sudo usermod -aG {group} {user}`, then log in again: "
    ) in got, got


def test_a_node_of_mode_000_says_its_mode_and_the_udev_rule(usb) -> None:  # type: ignore[no-untyped-def]
    """chmod 000 on the node: refused, naming the mode and the udev rule that mends it."""
    import grp

    _, link = usb
    os.chmod(link.cur.path, 0o000)
    group = grp.getgrgid(os.stat(link.cur.path).st_gid).gr_name
    got = _refused(f"arcos://{link.cur.path}?baud=9600")
    assert f"(c---------, group {group}) lets not even its group read and write it" in got, got
    assert 'GROUP="dialout", MODE="0660"' in got, got


def test_late_sips_wait_for_the_connect_timeout(usb, make_base) -> None:  # type: ignore[no-untyped-def]
    """SIPs that start 3 s after OPEN: connect(timeout_s=10) waits for them (OPEN sent
    again meanwhile) and connects with the motors on, rather than failing at 2.5 s."""
    emu, link = usb
    emu.late_s = 3.0
    base = make_base(f"arcos://{link.path}?baud=9600")
    t0 = time.monotonic()
    base.connect(timeout_s=10)
    took = time.monotonic() - t0
    assert (True, True) == (3.0 <= took < 6.0, base.status().motors_enabled), took


def test_no_sip_within_the_connect_timeout_says_the_timeout(usb, make_base) -> None:  # type: ignore[no-untyped-def]
    """SIPs later than the connect timeout: it fails at about the timeout, saying it."""
    emu, link = usb
    emu.late_s = 30.0
    base = make_base(f"arcos://{link.path}?baud=9600")
    t0 = time.monotonic()
    with pytest.raises(HalTimeoutError, match=r"no SIP after OPEN .* within the connect timeout"):
        base.connect(timeout_s=3)
    assert 2.5 <= time.monotonic() - t0 < 4.0


def test_hal_check_with_an_out_it_cannot_write_fails_before_the_robot_moves(  # type: ignore[no-untyped-def]
    make_emulator, tmp_path: Path
) -> None:
    """--out in a folder that cannot exist (under a file): `hal check` fails at its save
    step before it connects, and the robot got no motion command at all."""
    emu = make_emulator()
    blocker = tmp_path / "file"
    blocker.write_text("")
    out = blocker / "hal-check.jpg"
    res = subprocess.run(
        [sys.executable, "-m", "hal", "check", "--base", f"arcos://{emu.start_pty()}?baud=9600",
         "--camera", "sim://?robot=sim", "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    rep = json.loads(res.stdout)
    moved = [c for c in (Cmd.DHEAD, Cmd.HEAD, Cmd.RVEL, Cmd.ENABLE) if emu.received(c)]
    assert (1, f"save {out}", False, []) == (
        res.returncode, rep["error"]["step"], "base" in rep, moved
    ), rep  # fmt: skip
    assert f"cannot write {out}: Not a directory" in rep["error"]["message"], rep
