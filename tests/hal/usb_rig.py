"""A Pioneer behind a USB-serial adapter, emulated for tests (after the lab's walk harness,
walk/usbrobot.py): hal.arcos_emulator on a pty published as a symlink DIR/NAME, as udev
makes /dev/ttyUSB0, with a by-id symlink as udev makes /dev/serial/by-id/usb-...

The adapter can be unplugged (the pty closes, so the driver's fd hangs up, and both
symlinks go) and plugged in again under another name; the robot can be switched off (it
hears and says nothing, its session and odometry gone) and on, and can start its SIPs
late after OPEN.
"""

from __future__ import annotations

import time
from pathlib import Path

from hal.arcos import Cmd
from hal.arcos_emulator import ArcosEmulator
from hal.arcos_emulator.link import Link, PtyLink

#: What udev names a Prolific PL2303 adapter under /dev/serial/by-id.
BY_ID_NAME = "usb-Prolific_Technology_Inc._USB-Serial_Controller_D-if00-port0"


class UsbLink(Link):
    """A pty that comes and goes as a USB adapter's node does."""

    def __init__(self, folder: Path, name: str = "ttyUSB0") -> None:
        self.folder = folder
        self.by_id = folder / "by-id" / BY_ID_NAME
        self.by_id.parent.mkdir(exist_ok=True)
        self.cur: PtyLink | None = None
        self.name = ""
        self.plug(name)

    @property
    def path(self) -> Path:
        """The node's name now, e.g. DIR/ttyUSB0."""
        return self.folder / self.name

    def plug(self, name: str) -> None:
        """A new pty under DIR/NAME, the by-id link pointing at it (udev's order)."""
        self.cur = PtyLink()
        self.name = name
        for link, target in ((self.path, self.cur.path), (self.by_id, str(self.path))):
            if link.is_symlink():
                link.unlink()
            link.symlink_to(target)

    def unplug(self) -> None:
        """The node and its by-id link vanish; an fd still open on it hangs up."""
        for link in (self.path, self.by_id):
            if link.is_symlink():
                link.unlink()
        if self.cur is not None:
            self.cur.close()
        self.cur = None

    def read(self, timeout_s: float) -> bytes:
        c = self.cur
        if c is None:
            time.sleep(timeout_s)
            return b""
        try:
            return c.read(timeout_s)
        except (OSError, ValueError):  # closed under the read by unplug()
            return b""

    def write(self, data: bytes) -> None:
        c = self.cur
        if c is not None:
            c.write(data)

    def client_baud(self) -> int | None:
        c = self.cur
        return c.client_baud() if c is not None else None

    def close(self) -> None:
        self.unplug()


class UsbRobot(ArcosEmulator):
    """The emulator with a power switch, a motor power switch, and SIPs that may start
    `late_s` after OPEN."""

    powered = True
    motor_power = True
    late_s = 0.0

    def start_usb(self, folder: Path, name: str = "ttyUSB0") -> UsbLink:
        link = UsbLink(folder, name)
        self._start(link)
        return link

    def power(self, on: bool) -> None:
        with self._lock:
            if not on:
                self._end_session("power off")
                self.model.reset_odometry()
                self._out.clear()
            self.powered = on

    def motors(self, on: bool) -> None:
        """The motor power switch: off, the motors drop and ENABLE does nothing."""
        with self._lock:
            self.motor_power = on
            if not on:
                self.motors_enabled = False
                self.model.hold()

    def _command(self, cmd: int, arg: int | str | None) -> None:
        if cmd == Cmd.ENABLE and not self.motor_power:
            return
        super()._command(cmd, arg)

    def _receive(self, data: bytes, now: float) -> None:
        if self.powered:
            super()._receive(data, now)

    def _send(self, payload: bytes) -> None:
        if not self.powered:
            return
        opened = self._opened_at
        if (
            self.late_s
            and payload[0] in (0x32, 0x33)  # SIPs
            and opened is not None
            and time.monotonic() - opened < self.late_s
        ):
            return
        super()._send(payload)
