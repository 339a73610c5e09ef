"""What a serial port that will not open means, in words that say what to do.

A Pioneer on a USB-serial adapter gets a node (/dev/ttyUSB0, /dev/ttyACM0) only while the
adapter is plugged in, maybe under another name after a replug; the stable name is its
/dev/serial/by-id symlink (docs/hal.md, "A Pioneer on a USB-serial adapter"). These
helpers list the ports that are present, and name who holds or guards a port that is.
"""

from __future__ import annotations

import errno
import grp
import os
import pwd
import stat
from pathlib import Path

#: udev's stable names for USB serial adapters: one symlink per adapter, named after its
#: vendor, model and serial number, so a replug under another ttyUSB name keeps it.
BY_ID_DIR = Path("/dev/serial/by-id")

BUSY_ERRNOS = frozenset({errno.EAGAIN, errno.EBUSY})
DENIED_ERRNOS = frozenset({errno.EACCES, errno.EPERM})


def by_id_links(folder: Path | None = None) -> list[tuple[str, str]]:
    """(symlink, the node it points at) for every entry of `folder` (BY_ID_DIR), sorted;
    [] if none."""
    try:
        entries = sorted((folder or BY_ID_DIR).iterdir())
    except OSError:  # no USB serial adapter plugged in: udev has not made the folder
        return []
    return [(str(p), os.path.realpath(p)) for p in entries]


def present_ports(folder: Path | None = None) -> list[str]:
    """The serial ports present now: pyserial's list (ttyS with a UART behind it, ttyUSB,
    ttyACM...) and the by-id symlinks, each with the node it points at."""
    from serial.tools import list_ports  # lazily: only a port that is not there needs it

    links = by_id_links(folder)
    pointed = {node: link for link, node in links}
    out = [link + " -> " + node for link, node in links]
    out += [p.device for p in sorted(list_ports.comports()) if p.device not in pointed]
    return out


def not_found_hint(path: str, folder: Path | None = None) -> str:
    """What to try for a port `path` that is not there: the ports that are, and the by-id
    path to use (for a by-id path already: whether its adapter is plugged in)."""
    ports = present_ports(folder)
    if not ports:
        return (
            "no serial port is present at all (a USB-serial adapter unplugged, or its "
            "node removed at once by brltty: docs/hal.md, 'A Pioneer on a USB-serial "
            "adapter')"
        )
    links = by_id_links(folder)
    if "/by-id/" in path:
        use = "; is its adapter plugged in? (`sudo dmesg | tail` says what the kernel saw)"
    elif links:
        use = f"; on a USB-serial adapter use its stable name: arcos://{links[0][0]}?baud=auto"
    else:
        use = ""
    return "present: " + ", ".join(ports) + use


def _user() -> str:
    try:
        return pwd.getpwuid(os.geteuid()).pw_name
    except KeyError:  # a uid with no passwd entry (a container)
        return str(os.geteuid())


def _group(gid: int) -> str:
    try:
        return grp.getgrgid(gid).gr_name
    except KeyError:
        return str(gid)


def busy_hint(path: str) -> str:
    """Advice for a port another process holds (pyserial's exclusive lock refused)."""
    return (
        f"held by another process: `sudo systemctl stop robotd` if it is robotd, or "
        f"`fuser -v {path}` to see which"
    )


def denied_hint(path: str) -> str:
    """Advice for a port this user may not open, naming the user and the node's group."""
    user = _user()
    try:
        st = os.stat(path)
    except OSError as err:  # a folder on the way (a symlink's) that user may not enter
        return f"{user} may not even look at it ({err.strerror}): check `namei -l {path}`"
    group = _group(st.st_gid)
    mode = stat.filemode(st.st_mode)
    # the groups this process has: one joined since login is not among them yet
    in_group = st.st_gid in os.getgroups() or st.st_gid == os.getegid()
    group_rw = st.st_mode & 0o060 == 0o060
    if group_rw and not in_group:
        return (
            f"{user} is not in the {group} group that owns it ({mode}): "
            f"`sudo usermod -aG {group} {user}`, then log in again"
        )
    if not group_rw:
        return (
            f"its node ({mode}, group {group}) lets not even its group read and write it: "
            'a udev rule should give it GROUP="dialout", MODE="0660" (docs/hal.md)'
        )
    return (
        f"{user} is in its group {group} and the node ({mode}) lets the group in, yet it "
        "was refused: a sandbox (robotd.service's DeviceAllow) or a security module"
    )
