"""The CONFIG packet (type 0x20), the reply to CONFIG (18), P2OS 1.4 and later.

Fields come in the order ARIA reads them (ARCOS.md §5). Older firmware sends a shorter
packet, so parsing stops cleanly where the bytes end; fields never sent stay None.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

from robotd.errors import ProtocolError

CONFIG_TYPE = 0x20

# (field name, kind): "s" NUL-terminated string, else a struct code (LSB first).
FIELDS: tuple[tuple[str, str], ...] = (
    ("robot_class", "s"), ("subclass", "s"), ("serial", "s"), ("four_mots", "B"),
    ("rot_vel_top", "<H"), ("trans_vel_top", "<H"), ("rot_acc_top", "<H"),
    ("trans_acc_top", "<H"), ("pwm_max", "<H"), ("name", "s"), ("sip_cycle_ms", "B"),
    ("host_baud", "B"), ("aux1_baud", "B"), ("has_gripper", "<H"), ("front_sonar", "<H"),
    ("rear_sonar", "B"), ("low_battery_dv", "<H"), ("rev_count", "<H"), ("watchdog_ms", "<H"),
    ("normal_mpacs", "B"), ("stall_val", "<H"), ("stall_count", "<H"), ("joy_vel", "<H"),
    ("joy_rot_vel", "<H"), ("rot_vel_max", "<H"), ("trans_vel_max", "<H"), ("rot_accel", "<H"),
    ("rot_decel", "<H"), ("rot_kp", "<H"), ("rot_kv", "<H"), ("rot_ki", "<H"),
    ("trans_accel", "<H"), ("trans_decel", "<H"), ("trans_kp", "<H"), ("trans_kv", "<H"),
    ("trans_ki", "<H"), ("front_bumps", "B"), ("rear_bumps", "B"), ("charger", "B"),
    ("sonar_cycle", "B"), ("auto_baud", "B"), ("has_gyro", "B"), ("drift_factor", "<h"),
    ("aux2_baud", "B"), ("aux3_baud", "B"), ("ticks_mm", "<H"), ("shutdown_voltage", "<H"),
    ("firmware_version", "s"), ("gyro_cw", "<H"), ("gyro_ccw", "<H"),
    ("kinematics_delay", "B"), ("lat_vel_top", "<H"), ("lat_accel_top", "<H"),
    ("lat_vel_max", "<H"), ("lat_accel", "<H"), ("lat_decel", "<H"),
    ("powerbot_charge_threshold", "<H"), ("pdb_port", "B"), ("gyro_rate_limit", "<H"),
    ("high_temperature_shutdown", "b"), ("power_bits", "<H"), ("battery_type", "B"),
    ("soc_low", "<H"), ("soc_shutdown", "<H"), ("bootloader_version", "s"),
    ("config_flags", "<I"), ("gyro_fw_version", "<h"),
)  # fmt: skip
FIELD_NAMES = tuple(name for name, _ in FIELDS)


@dataclass(frozen=True)
class ArcosConfig:
    """The CONFIG fields that were present (`values`), with typed shortcuts."""

    values: dict[str, Any]

    def get(self, name: str, default: Any = None) -> Any:
        return self.values.get(name, default)

    @property
    def watchdog_ms(self) -> int | None:
        return self.values.get("watchdog_ms")

    @property
    def firmware_version(self) -> str:
        return str(self.values.get("firmware_version", ""))

    @property
    def can_change_baud(self) -> bool:
        """ARIA switches baud only when AutoBaud is 2 (ARCOS.md §2.1, §5 field 41)."""
        return self.values.get("auto_baud") == 2


def parse_config(payload: bytes) -> ArcosConfig:
    """Decode a CONFIG payload (type byte 0x20 first), stopping where the bytes end."""
    if not payload or payload[0] != CONFIG_TYPE:
        raise ProtocolError("not a CONFIG packet (type byte is not 0x20)")
    values: dict[str, Any] = {}
    pos = 1
    for name, kind in FIELDS:
        if pos >= len(payload):
            break
        if kind == "s":
            end = payload.find(b"\x00", pos)
            if end < 0:  # unterminated last string: take what is there
                end = len(payload)
            values[name] = payload[pos:end].decode("latin-1", errors="replace")
            pos = end + 1
            continue
        size = struct.calcsize(kind)
        if pos + size > len(payload):
            break
        (values[name],) = struct.unpack_from(kind, payload, pos)
        pos += size
    return ArcosConfig(values)


def encode_config(values: dict[str, Any], last_field: str = "powerbot_charge_threshold") -> bytes:
    """A CONFIG payload (the emulator's side) with every field up to `last_field`
    (AMRISim stops at the Powerbot charge threshold); missing values are 0 or ""."""
    unknown = set(values) - set(FIELD_NAMES)
    if unknown:
        raise ProtocolError(f"unknown CONFIG field(s): {sorted(unknown)}")
    if last_field not in FIELD_NAMES:
        raise ProtocolError(f"unknown CONFIG field {last_field!r}")
    out = bytearray([CONFIG_TYPE])
    for name, kind in FIELDS:
        value = values.get(name)
        if kind == "s":
            out += str(value or "").encode("latin-1") + b"\x00"
        else:
            out += struct.pack(kind, value or 0)
        if name == last_field:
            break
    return bytes(out)
