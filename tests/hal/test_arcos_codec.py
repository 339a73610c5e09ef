"""Codec tests: every worked example of ARCOS.md, byte for byte."""

from __future__ import annotations

import pytest

from hal.arcos import (
    Cmd,
    Identity,
    checksum,
    decode_command,
    encode_command,
    encode_identity,
    frame,
    parse_identity,
    parse_sip,
    unframe,
)
from robotd.errors import ProtocolError

# (command, argument, the packet ARCOS.md §1.5 prints)
WORKED_COMMANDS = [
    (Cmd.SYNC0, None, "FA FB 03 00 00 00"),
    (Cmd.SYNC1, None, "FA FB 03 01 00 01"),
    (Cmd.SYNC2, None, "FA FB 03 02 00 02"),
    (Cmd.STOP, None, "FA FB 03 1D 00 1D"),
    (Cmd.E_STOP, None, "FA FB 03 37 00 37"),
    (Cmd.SETO, None, "FA FB 03 07 00 07"),
    (Cmd.ENABLE, 1, "FA FB 06 04 3B 01 00 05 3B"),
    (Cmd.OPEN, 1, "FA FB 06 01 3B 01 00 02 3B"),
    (Cmd.DHEAD, 90, "FA FB 06 0D 3B 5A 00 67 3B"),
    (Cmd.DHEAD, -45, "FA FB 06 0D 1B 2D 00 3A 1B"),
    (Cmd.VEL, -200, "FA FB 06 0B 1B C8 00 D3 1B"),
    (Cmd.VEL, 300, "FA FB 06 0B 3B 2C 01 37 3C"),
    (Cmd.RVEL, 30, "FA FB 06 15 3B 1E 00 33 3B"),
    (Cmd.SETRV, 60, "FA FB 06 0A 3B 3C 00 46 3B"),
    (Cmd.SETA, -300, "FA FB 06 05 1B 2C 01 31 1C"),
    (Cmd.HEAD, -170, "FA FB 06 0C 1B AA 00 B6 1B"),
    (Cmd.MOVE, -500, "FA FB 06 08 1B F4 01 FC 1C"),
    (Cmd.SONAR, 0, "FA FB 06 1C 3B 00 00 1C 3B"),
    (Cmd.CONFIG, 1, "FA FB 06 12 3B 01 00 13 3B"),
    (42, "hi", "FA FB 07 2A 2B 02 68 69 2C FA"),
]

SYNC2_REPLY = "FA FB 18 02 41 4D 52 49 53 69 6D 00 50 69 6F 6E 65 65 72 00 70 32 64 78 00 EA BD"
AMRISIM_SIP = (
    "FA FB 26 32 00 00 00 00 00 00 00 00 00 00 82 00 00 00 00 01 00 00 00 00 00 00 FF FF "
    "82 00 00 00 00 00 00 00 00 81 00 B5 03"
)


@pytest.mark.parametrize(("cmd", "arg", "wire"), WORKED_COMMANDS)
def test_worked_command_bytes(cmd: int, arg: int | str | None, wire: str) -> None:
    """Each command of the ARCOS.md table encodes to exactly the printed bytes."""
    assert bytes.fromhex(wire) == frame(encode_command(cmd, arg))


@pytest.mark.parametrize(("cmd", "arg", "wire"), WORKED_COMMANDS)
def test_worked_command_decodes(cmd: int, arg: int | str | None, wire: str) -> None:
    """The robot side reads each printed packet back as the command and argument."""
    assert (int(cmd), arg) == decode_command(unframe(bytes.fromhex(wire)))


def test_string_checksum_odd_byte_xor() -> None:
    """The odd trailing byte is XORed into the low byte: 0x2C93 ^ 0x69 = 0x2CFA."""
    assert 0x2CFA == checksum(bytes.fromhex("2A 2B 02 68 69"))


def test_sync2_reply_checksum() -> None:
    """The AMRISim SYNC2 reply frames to the bytes probed, checksum EA BD."""
    payload = encode_identity(Identity("AMRISim", "Pioneer", "p2dx"))
    assert bytes.fromhex(SYNC2_REPLY) == frame(payload)


def test_sync2_reply_identity() -> None:
    """The SYNC2 reply decodes to name, class and subclass."""
    assert Identity("AMRISim", "Pioneer", "p2dx") == parse_identity(
        unframe(bytes.fromhex(SYNC2_REPLY))
    )


def test_amrisim_sip_decodes_field_by_field() -> None:
    """The probed AMRISim SIP decodes as ARCOS.md §4.4 says."""
    sip = parse_sip(unframe(bytes.fromhex(AMRISIM_SIP)))
    got = (
        sip.type, sip.x_raw, sip.y_raw, sip.th_raw, sip.left_vel, sip.right_vel,
        sip.battery_dv, sip.stall_bumpers, sip.control, sip.flags, sip.compass, sip.sonar,
        sip.grip_state, sip.anport, sip.analog, sip.digin, sip.digout, sip.battery_x10,
        sip.charge_state, sip.rot_vel_ddeg_s, sip.fault_flags, sip.lat_vel,
        sip.temperature_c, sip.state_of_charge, sip.motors_enabled, sip.battery_v,
    )  # fmt: skip
    want = (
        0x32, 0, 0, 0, 0, 0, 130, 0, 0, 1, 0, (), 0, 0, 0, 0xFF, 0xFF, 130, 0, 0, 0, 0,
        -127, 0, True, 13.0,
    )  # fmt: skip
    assert want == got


def test_amrisim_sip_checksum() -> None:
    """The probed SIP's checksum B5 03 is what our checksum computes."""
    raw = bytes.fromhex(AMRISIM_SIP)
    assert 0xB503 == checksum(raw[3:-2])


def test_driving_sip_fragment() -> None:
    """x = 0x00D2 = 210 counts and L = R = 100 mm/s, from the moving SIP fragment."""
    payload = bytes.fromhex("32 D2 00 00 00 00 00 64 00 64 00 82 00 00 00 00 01 00 00 00")
    sip = parse_sip(payload)
    assert (210, 100, 100) == (sip.x_raw, sip.left_vel, sip.right_vel)


def test_p2os_sip_without_extras() -> None:
    """An original P2OS SIP (ends after DIGOUT) parses with the extras None."""
    payload = bytes.fromhex(
        "32 00 00 00 00 00 00 00 00 00 00 78 00 00 00 00 01 00 00 00 00 00 00 FF FF"
    )
    sip = parse_sip(payload)
    assert (0xFF, None) == (sip.digout, sip.battery_x10)


def test_sip_head_too_short_raises() -> None:
    """A SIP shorter than the fixed head is a ProtocolError naming the length."""
    with pytest.raises(ProtocolError, match="fixed head"):
        parse_sip(b"\x32\x00\x00")


def test_sip_sonar_truncated_raises() -> None:
    """A sonar count larger than the bytes present is a ProtocolError."""
    with pytest.raises(ProtocolError, match="sonar"):
        parse_sip(bytes(19).replace(b"\x00", b"\x32", 1) + b"\x05")


def test_sip_bits() -> None:
    """Stall, bumper and e-stop bits decode from their ARCOS positions."""
    payload = bytearray(20)
    payload[0] = 0x33
    payload[12:14] = (0x0101 | (0b101 << 9) | (0b11 << 1)).to_bytes(2, "little")
    payload[16:18] = (0x0020).to_bytes(2, "little")
    sip = parse_sip(bytes(payload))
    assert (True, True, 0b101, 0b11, True, False) == (
        sip.left_stall, sip.right_stall, sip.bumpers_front, sip.bumpers_rear, sip.estop,
        sip.motors_enabled,
    )  # fmt: skip


def test_frame_too_long_raises() -> None:
    """A payload that would make a packet over 200 bytes is refused."""
    with pytest.raises(ProtocolError, match="200"):
        frame(bytes(196))


def test_unframe_bad_checksum_raises() -> None:
    """A flipped checksum byte is a ProtocolError."""
    with pytest.raises(ProtocolError, match="checksum"):
        unframe(bytes.fromhex("FA FB 03 1D 00 1E"))


def test_integer_argument_too_large_raises() -> None:
    """An argument outside 16-bit magnitude is refused."""
    with pytest.raises(ProtocolError, match="16 bits"):
        encode_command(Cmd.VEL, 70000)
