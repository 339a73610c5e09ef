"""Property tests: the Packetizer never crashes on any bytes and resyncs after garbage;
SIP, CONFIG and odometry round trips and wraps."""

from __future__ import annotations

import contextlib
import math

from hypothesis import given, settings
from hypothesis import strategies as st

from hal.arcos import (
    ArcosConfig,
    OdometryIntegrator,
    Packetizer,
    Sip,
    encode_config,
    encode_sip,
    factors_for,
    frame,
    parse_config,
    parse_sip,
)

payloads = st.binary(min_size=1, max_size=60)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600), st.integers(min_value=1, max_value=64))
def test_random_bytes_never_crash(data: bytes, chunk: int) -> None:
    """Any byte stream, fed in any chunk size, yields only well-framed payloads."""
    p = Packetizer()
    for i in range(0, len(data), chunk):
        for payload in p.feed(data[i : i + chunk]):
            assert 1 <= len(payload) <= 202


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300), st.lists(payloads, min_size=1, max_size=5))
def test_resync_after_garbage(garbage: bytes, packets: list[bytes]) -> None:
    """Valid packets after arbitrary garbage plus a flush gap are all recovered."""
    p = Packetizer()
    p.feed(garbage)
    # A false header in the garbage may claim up to 197 bytes; real firmware's idle gap is
    # what lets the hunt move on, so we feed that many zero bytes, then the packets.
    p.feed(bytes(210))
    got: list[bytes] = []
    for pkt in packets:
        got += p.feed(frame(pkt))
    assert packets == got[-len(packets) :]


@settings(max_examples=300, deadline=None)
@given(
    st.lists(payloads, min_size=2, max_size=6),
    st.integers(min_value=0, max_value=10_000),
    st.integers(min_value=0, max_value=255),
)
def test_corrupted_byte_loses_at_most_its_neighbours(
    packets: list[bytes], where: int, xor: int
) -> None:
    """One corrupted byte costs at most the packet it hits plus the next one."""
    stream = bytearray(b"".join(frame(pk) for pk in packets))
    stream[where % len(stream)] ^= xor or 0x55
    p = Packetizer()
    got = p.feed(bytes(stream)) + p.feed(bytes(210))
    # Every intact packet that is not the hit one or its follower must come through.
    assert len(got) >= len(packets) - 2


def test_packetizer_counts_bad_packets() -> None:
    """A packet with a bad checksum is counted and the next good one still comes out."""
    p = Packetizer()
    bad = bytearray(frame(b"\x1d"))
    bad[-1] ^= 1
    got = p.feed(bytes(bad) + frame(b"\x37"))
    assert ([b"\x37"], 1) == (got, p.bad_packets)


def test_packetizer_split_header() -> None:
    """A header split across two reads is kept and the packet completes."""
    p = Packetizer()
    pkt = frame(b"\x04\x3b\x01\x00")
    assert [b"\x04\x3b\x01\x00"] == p.feed(pkt[:1]) + p.feed(pkt[1:])


sips = st.builds(
    Sip,
    type=st.sampled_from([0x32, 0x33]),
    x_raw=st.integers(0, 0x7FFF),
    y_raw=st.integers(0, 0x7FFF),
    th_raw=st.integers(-2048, 2047),
    left_vel=st.integers(-2000, 2000),
    right_vel=st.integers(-2000, 2000),
    battery_dv=st.integers(0, 255),
    stall_bumpers=st.integers(0, 0xFFFF),
    control=st.integers(-2048, 2047),
    flags=st.integers(0, 0xFFFF),
    compass=st.integers(0, 255),
    sonar=st.lists(st.tuples(st.integers(0, 31), st.integers(0, 0xFFFF)), max_size=16).map(tuple),
    grip_state=st.integers(0, 255),
    anport=st.integers(0, 255),
    analog=st.integers(0, 255),
    digin=st.integers(0, 255),
    digout=st.integers(0, 255),
    battery_x10=st.integers(0, 0xFFFF),
    charge_state=st.integers(0, 255),
    rot_vel_ddeg_s=st.integers(-5000, 5000),
    fault_flags=st.integers(0, 0xFFFF),
    lat_vel=st.integers(-2000, 2000),
    temperature_c=st.integers(-127, 127),
    state_of_charge=st.integers(0, 100),
)


@settings(max_examples=200, deadline=None)
@given(sips)
def test_sip_round_trip(sip: Sip) -> None:
    """encode_sip then parse_sip gives the same SIP."""
    assert sip == parse_sip(encode_sip(sip))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=120))
def test_sip_parser_garbage_only_protocol_error(data: bytes) -> None:
    """parse_sip on any bytes returns a Sip or raises ProtocolError, nothing else."""
    from robotd.errors import ProtocolError

    with contextlib.suppress(ProtocolError):
        parse_sip(b"\x32" + data)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=160))
def test_config_parser_any_bytes(data: bytes) -> None:
    """parse_config never fails on a truncated or noisy CONFIG body."""
    assert isinstance(parse_config(b"\x20" + data), ArcosConfig)


def test_config_round_trip_amrisim_like() -> None:
    """A CONFIG ending at the Powerbot threshold parses back its watchdog and firmware."""
    cfg = parse_config(
        encode_config(
            {"robot_class": "Pioneer", "subclass": "p2dx", "serial": "EMU", "name": "emu",
             "sip_cycle_ms": 100, "watchdog_ms": 2000, "firmware_version": "E.1",
             "auto_baud": 2},
        )
    )  # fmt: skip
    assert (2000, "E.1", True, "p2dx") == (
        cfg.watchdog_ms,
        cfg.firmware_version,
        cfg.can_change_baud,
        cfg.get("subclass"),
    )


def test_config_old_firmware_short_packet() -> None:
    """A CONFIG that ends before the watchdog field leaves watchdog_ms None."""
    cfg = parse_config(encode_config({"subclass": "p2dx"}, last_field="rev_count"))
    assert (None, "") == (cfg.watchdog_ms, cfg.firmware_version)


def test_odometry_x_wraps_15_bit() -> None:
    """Crossing the 15-bit x counter's wrap keeps counting forward (ARIA's rule)."""
    odo = OdometryIntegrator(factors_for("p2dx"))
    odo.update(0x7FF0, 0, 0)
    start = odo.x_mm
    odo.update(0x0010, 0, 0)  # +0x20 counts across the wrap
    assert math.isclose(0x20 * 0.84, odo.x_mm - start)


def test_odometry_heading_wraps_and_unwraps() -> None:
    """Turning through +-180 keeps the unwrapped heading continuous."""
    odo = OdometryIntegrator(factors_for("p2dx"))
    for th in (1900, 2047, -2048, -1900):  # 167 deg -> past 180 -> -167 deg
        odo.update(0, 0, th)
    assert math.isclose((4096 - 1900) * 360 / 4096, odo.heading_unwrapped_deg)


def test_odometry_full_turn_counts_360() -> None:
    """Forty SIPs of +~9 degrees each integrate to the full angle, not its wrap."""
    odo = OdometryIntegrator(factors_for("p2dx"))
    th = 0
    for _ in range(41):
        odo.update(0, 0, (th + 2048) % 4096 - 2048)
        th += 100
    assert math.isclose(4000 * 360 / 4096, odo.heading_unwrapped_deg)


def test_factors_by_subclass_case_insensitive() -> None:
    """P2DX and p2dx select the same 0.84 mm/count factor."""
    assert (0.84, 0.268, True) == (
        factors_for("P2DX").dist_mm,
        factors_for("p2dx").range_mm,
        factors_for("p2dx").known,
    )


def test_factors_unknown_subclass_flagged() -> None:
    """An unknown subclass falls back to ARCOS-native mm and says it is unknown."""
    f = factors_for("p9zz")
    assert (1.0, False) == (f.dist_mm, f.known)


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=1, max_size=40))
def test_command_decoder_any_payload(data: bytes) -> None:
    """The robot side decodes any payload to a command number without raising."""
    from hal.arcos import decode_command

    assert data[0] == decode_command(data)[0]


@settings(max_examples=200, deadline=None)
@given(st.integers(min_value=-0xFFFF, max_value=0xFFFF), st.integers(min_value=0, max_value=255))
def test_integer_command_round_trip(value: int, cmd: int) -> None:
    """Any 16-bit-magnitude argument survives encode/decode with its sign."""
    from hal.arcos import decode_command, encode_command

    assert (cmd, value) == decode_command(encode_command(cmd, value))


@settings(max_examples=200, deadline=None)
@given(st.lists(payloads, min_size=1, max_size=8), st.binary(min_size=1, max_size=80))
def test_live_stream_recovers_after_noise(packets: list[bytes], noise: bytes) -> None:
    """On a live link, after any noise burst the reader is back in step: a false header
    can hold at most 207 bytes, so the SIPs that keep arriving come out again."""
    p = Packetizer()
    sip = b"\x32" + bytes(40)
    got = p.feed(noise + b"".join(frame(x) for x in packets) + frame(sip) * 6)
    assert [sip] == got[-1:]


@settings(max_examples=200, deadline=None)
@given(st.lists(payloads, min_size=1, max_size=8), st.binary(max_size=80))
def test_noise_without_header_bytes_loses_nothing(packets: list[bytes], noise: bytes) -> None:
    """Noise that holds no 0xFA costs no packet at all."""
    p = Packetizer()
    clean = noise.replace(b"\xfa", b"")
    assert packets == p.feed(clean + b"".join(frame(x) for x in packets))


def test_false_long_header_does_not_hold_back_a_packet() -> None:
    """Noise FA FB C5 (a header claiming 200 bytes) in front of a valid packet does not
    hold that packet back until 200 bytes have arrived."""
    p = Packetizer()
    assert [b"\x32\x01\x02"] == p.feed(b"\xfa\xfb\xc5" + frame(b"\x32\x01\x02"))


def test_count_over_200_bytes_is_noise() -> None:
    """A count that makes a packet longer than 200 bytes is rejected at once."""
    p = Packetizer()
    p.feed(b"\xfa\xfb\xc6")
    assert (1, 0) == (p.bad_packets, p.pending)
