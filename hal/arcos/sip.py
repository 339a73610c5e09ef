"""Server packets: the standard SIP (0x30-0x34) and the SYNC2 identity.

The parser is lenient the way ARCOS.md §4.3 advises: the fixed 20-byte head and the sonar
list are required; the five I/O bytes and each ARCOS extra are read only while bytes
remain; anything beyond is ignored. Raw units are kept; conversion is the caller's job
(hal.arcos.factors), because the factors depend on the subclass.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

from robotd.errors import ProtocolError

#: Every type byte that is a standard SIP (0x32 stopped, 0x33 moving; 0x30/0x31/0x34 older).
SIP_TYPES = frozenset({0x30, 0x31, 0x32, 0x33, 0x34})
SIP_HEAD_BYTES = 20  # type .. sonar count

FLAG_MOTORS = 0x0001
FLAG_SONAR = 0x001E
FLAG_ESTOP = 0x0060


@dataclass(frozen=True)
class Sip:
    """One standard SIP in raw units. Optional fields are None when the firmware omits them."""

    type: int
    x_raw: int  # 15-bit unsigned odometry counter
    y_raw: int
    th_raw: int  # int16, AngleConvFactor counts
    left_vel: int  # VelConvFactor units
    right_vel: int
    battery_dv: int  # decivolts
    stall_bumpers: int
    control: int
    flags: int
    compass: int
    sonar: tuple[tuple[int, int], ...] = ()
    grip_state: int | None = None
    anport: int | None = None
    analog: int | None = None
    digin: int | None = None
    digout: int | None = None
    battery_x10: int | None = None
    charge_state: int | None = None
    rot_vel_ddeg_s: int | None = None  # 0.1 deg/s
    fault_flags: int | None = None
    lat_vel: int | None = None
    temperature_c: int | None = None
    state_of_charge: int | None = None
    extra: bytes = field(default=b"", repr=False)

    @property
    def motors_enabled(self) -> bool:
        return bool(self.flags & FLAG_MOTORS)

    @property
    def estop(self) -> bool:
        return bool(self.flags & FLAG_ESTOP)

    @property
    def left_stall(self) -> bool:
        return bool(self.stall_bumpers & 0x0001)

    @property
    def right_stall(self) -> bool:
        return bool(self.stall_bumpers & 0x0100)

    @property
    def bumpers_rear(self) -> int:
        return (self.stall_bumpers >> 1) & 0x7F

    @property
    def bumpers_front(self) -> int:
        return (self.stall_bumpers >> 9) & 0x7F

    @property
    def battery_v(self) -> float:
        if self.battery_x10 is not None and self.battery_x10 > 0:
            return self.battery_x10 / 10.0
        return self.battery_dv / 10.0


# (name, struct code) of the optional tail, in wire order (ARCOS.md §4.2).
_IO = (("grip_state", "B"), ("anport", "B"), ("analog", "B"), ("digin", "B"), ("digout", "B"))
_EXTRAS = (
    ("battery_x10", "<H"),
    ("charge_state", "B"),
    ("rot_vel_ddeg_s", "<h"),
    ("fault_flags", "<H"),
    ("lat_vel", "<h"),
    ("temperature_c", "b"),
    ("state_of_charge", "B"),
)
_HEAD = struct.Struct("<BHHhhhBHhHBB")


def parse_sip(payload: bytes) -> Sip:
    """Decode a standard SIP payload (type byte first). Raises ProtocolError when the
    type is not a SIP, the head is short, or the sonar list is cut off."""
    if not payload or payload[0] not in SIP_TYPES:
        kind = f"0x{payload[0]:02X}" if payload else "empty"
        raise ProtocolError(f"not a standard SIP (type {kind})")
    if len(payload) < SIP_HEAD_BYTES:
        raise ProtocolError(f"SIP has {len(payload)} bytes; the fixed head needs {SIP_HEAD_BYTES}")
    (typ, x, y, th, lv, rv, batt, sb, ctl, flags, compass, n_sonar) = _HEAD.unpack_from(payload)
    pos = SIP_HEAD_BYTES
    if len(payload) < pos + 3 * n_sonar:
        raise ProtocolError(
            f"SIP says {n_sonar} sonar readings but only {len(payload) - pos} bytes follow"
        )
    sonar = tuple(
        (payload[pos + 3 * i], payload[pos + 3 * i + 1] | (payload[pos + 3 * i + 2] << 8))
        for i in range(n_sonar)
    )
    pos += 3 * n_sonar
    opt: dict[str, int] = {}
    for name, code in _IO + _EXTRAS:
        size = struct.calcsize(code)
        if len(payload) < pos + size:
            break
        (opt[name],) = struct.unpack_from(code, payload, pos)
        pos += size
    return Sip(
        type=typ,
        x_raw=x & 0x7FFF,
        y_raw=y & 0x7FFF,
        th_raw=th,
        left_vel=lv,
        right_vel=rv,
        battery_dv=batt,
        stall_bumpers=sb,
        control=ctl,
        flags=flags,
        compass=compass,
        sonar=sonar,
        extra=bytes(payload[pos:]),
        **opt,
    )


def encode_sip(sip: Sip, fields: str = "arcos") -> bytes:
    """The payload for `sip` (the emulator's side). `fields`: "p2os" ends after the five
    I/O bytes as original P2OS does; "arcos" adds every extra (missing ones as 0).
    x/y are masked to 15 bits as the firmware's counters are."""
    if len(sip.sonar) > 50:
        raise ProtocolError("at most 50 sonar readings fit in one SIP")
    out = bytearray(
        _HEAD.pack(
            sip.type,
            sip.x_raw & 0x7FFF,
            sip.y_raw & 0x7FFF,
            sip.th_raw,
            sip.left_vel,
            sip.right_vel,
            sip.battery_dv & 0xFF,
            sip.stall_bumpers & 0xFFFF,
            sip.control,
            sip.flags & 0xFFFF,
            sip.compass & 0xFF,
            len(sip.sonar),
        )
    )
    for num, rng in sip.sonar:
        out += struct.pack("<BH", num, rng)
    tail = _IO if fields == "p2os" else _IO + _EXTRAS
    for name, code in tail:
        value = getattr(sip, name)
        out += struct.pack(code, 0 if value is None else value)
    return bytes(out)


@dataclass(frozen=True)
class Identity:
    """The SYNC2 reply: FLASH-stored robot name, class and subclass."""

    name: str
    robot_class: str
    subclass: str


def parse_identity(payload: bytes) -> Identity:
    """Decode the SYNC2 reply (type 2, three NUL-terminated strings; missing ones empty)."""
    if not payload or payload[0] != 0x02:
        raise ProtocolError("not a SYNC2 reply (type byte is not 0x02)")
    parts = payload[1:].split(b"\x00")
    texts = [p.decode("latin-1", errors="replace").strip() for p in parts[:3]]
    texts += [""] * (3 - len(texts))
    return Identity(*texts)


def encode_identity(ident: Identity) -> bytes:
    """The SYNC2 reply payload for `ident`."""
    return b"\x02" + b"".join(
        s.encode("latin-1") + b"\x00" for s in (ident.name, ident.robot_class, ident.subclass)
    )
