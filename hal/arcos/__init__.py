"""The ARCOS / P2OS protocol as pure data: framing, commands, SIP and CONFIG parsing.

Nothing here does I/O or imports `serial`; the driver (hal.base.arcos) and the robot
emulator (hal.arcos_emulator) wrap these functions around their byte streams.
See docs/ARCOS.md for the protocol facts and their sources.
"""

from hal.arcos.commands import Cmd, decode_command, encode_command
from hal.arcos.config import ArcosConfig, encode_config, parse_config
from hal.arcos.factors import ConvFactors, factors_for
from hal.arcos.framing import MAX_FRAME_BYTES, Packetizer, checksum, frame, unframe
from hal.arcos.odometry import OdometryIntegrator
from hal.arcos.sip import (
    SIP_TYPES,
    Identity,
    Sip,
    encode_identity,
    encode_sip,
    parse_identity,
    parse_sip,
)

__all__ = [
    "MAX_FRAME_BYTES",
    "SIP_TYPES",
    "ArcosConfig",
    "Cmd",
    "ConvFactors",
    "Identity",
    "OdometryIntegrator",
    "Packetizer",
    "Sip",
    "checksum",
    "decode_command",
    "encode_command",
    "encode_config",
    "encode_identity",
    "encode_sip",
    "factors_for",
    "frame",
    "parse_config",
    "parse_identity",
    "parse_sip",
    "unframe",
]
