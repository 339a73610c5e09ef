"""ARCOS client commands: numbers, and their encoding as packet payloads.

Integer arguments go out as a type byte plus two bytes LSB first: 0x3B for zero and
positive values, 0x1B plus the *magnitude* for negative ones (real firmware negates it;
ARCOS.md §1.3). Strings are 0x2B, a length byte, then the characters.
"""

from __future__ import annotations

from enum import IntEnum

from robotd.errors import ProtocolError

ARG_INT = 0x3B
ARG_NINT = 0x1B
ARG_STR = 0x2B


class Cmd(IntEnum):
    """Command numbers (ARCOS.md §3)."""

    SYNC0 = 0
    PULSE = 0
    SYNC1 = 1
    OPEN = 1
    SYNC2 = 2
    CLOSE = 2
    POLLING = 3
    ENABLE = 4
    SETA = 5
    SETV = 6
    SETO = 7
    MOVE = 8
    ROTATE = 9
    SETRV = 10
    VEL = 11
    HEAD = 12
    DHEAD = 13
    SAY = 15
    CONFIG = 18
    ENCODER = 19
    RVEL = 21
    DCHEAD = 22
    SETRA = 23
    SONAR = 28
    STOP = 29
    DIGOUT = 30
    VEL2 = 32
    BUMPSTALL = 44
    HOSTBAUD = 50
    E_STOP = 55
    BATTEST = 250
    RESET = 253


#: HOSTBAUD argument for each rate (ARCOS.md §2.1).
HOSTBAUD_CODES = {9600: 0, 19200: 1, 38400: 2, 57600: 3, 115200: 4}


def encode_command(cmd: int, arg: int | str | None = None) -> bytes:
    """The payload for command `cmd` with an optional int or string argument.

    Raises ProtocolError when the integer does not fit in 16 bits (sign plus magnitude)
    or the string is longer than 199 characters.
    """
    if not 0 <= int(cmd) <= 255:
        raise ProtocolError(f"ARCOS command number must be 0..255, got {cmd}")
    head = bytes([int(cmd)])
    if arg is None:
        return head
    if isinstance(arg, str):
        data = arg.encode("latin-1")
        if len(data) > 199:
            raise ProtocolError(f"ARCOS string argument is {len(data)} chars; at most 199 fit")
        return head + bytes([ARG_STR, len(data)]) + data
    value = int(arg)
    if not -0xFFFF <= value <= 0xFFFF:
        raise ProtocolError(f"ARCOS integer argument {value} does not fit in 16 bits")
    kind = ARG_NINT if value < 0 else ARG_INT
    mag = abs(value)
    return head + bytes([kind, mag & 0xFF, mag >> 8])


def decode_command(payload: bytes) -> tuple[int, int | str | None]:
    """(command number, argument) from a client payload, as the robot reads it.

    Lenient the way firmware is: a missing or short argument reads as None. A string's
    length byte is trusted only as far as bytes exist.
    """
    if not payload:
        raise ProtocolError("empty ARCOS command payload")
    cmd = payload[0]
    if len(payload) < 2:
        return cmd, None
    kind = payload[1]
    if kind in (ARG_INT, ARG_NINT) and len(payload) >= 4:
        mag = payload[2] | (payload[3] << 8)
        return cmd, -mag if kind == ARG_NINT else mag
    if kind == ARG_STR and len(payload) >= 3:
        n = payload[2]
        return cmd, payload[3 : 3 + n].decode("latin-1")
    return cmd, None
