"""ARCOS packet framing: header 0xFA 0xFB, count byte, payload, big-endian checksum.

`frame`/`unframe` build and check one packet; `Packetizer` cuts packets out of an
arbitrary byte stream (the pyserial `threaded.Packetizer` idea, without the I/O): it
hunts for the header, trusts the count byte only as far as the checksum confirms it, and
after a bad packet resumes the hunt one byte after the false header, so garbage,
truncation and corruption cost at most the packets they touch. While it waits for the
rest of a long packet, a complete, checksummed packet at a later header unmasks the first
as noise: three noise bytes that look like a header never hold back the SIPs behind them.
"""

from __future__ import annotations

from robotd.errors import ProtocolError

HEADER = b"\xfa\xfb"
#: Every source agrees that 200 bytes in total is safe (ARCOS.md §1.1).
MAX_FRAME_BYTES = 200
#: The robot never sends more than 200 bytes in all (ARCOS.md §1.1: count + 3 <= 200); a
#: longer claim is noise, and waiting for it would only delay the real packets behind it.
MAX_COUNT = MAX_FRAME_BYTES - 3
#: A packet needs at least a type byte and the two checksum bytes.
MIN_COUNT = 3


def checksum(payload: bytes) -> int:
    """The ARCOS checksum of `payload` (the bytes after the count byte, before the sum).

    Pairs of bytes are added as big-endian words modulo 2**16; an odd last byte is XORed
    into the low byte (ARCOS.md §1.4).
    """
    c = 0
    n = len(payload)
    for i in range(0, n - 1, 2):
        c = (c + ((payload[i] << 8) | payload[i + 1])) & 0xFFFF
    if n % 2:
        c ^= payload[-1]
    return c


def frame(payload: bytes) -> bytes:
    """The complete packet for `payload`. Raises ProtocolError when empty or over 200 bytes."""
    if not payload:
        raise ProtocolError("an ARCOS packet needs at least a command or type byte")
    total = len(payload) + 5
    if total > MAX_FRAME_BYTES:
        raise ProtocolError(
            f"ARCOS packet of {total} bytes is over the {MAX_FRAME_BYTES}-byte limit"
        )
    c = checksum(payload)
    return HEADER + bytes([len(payload) + 2]) + payload + bytes([c >> 8, c & 0xFF])


def unframe(packet: bytes) -> bytes:
    """The payload of one complete packet. Raises ProtocolError naming what is wrong."""
    if len(packet) < MIN_COUNT + 3 or packet[:2] != HEADER:
        raise ProtocolError(
            f"not an ARCOS packet (no FA FB header or too short): {packet.hex(' ')}"
        )
    count = packet[2]
    if count + 3 != len(packet):
        raise ProtocolError(
            f"ARCOS count byte says {count + 3} bytes but the packet has {len(packet)}"
        )
    payload = packet[3:-2]
    got = (packet[-2] << 8) | packet[-1]
    want = checksum(payload)
    if got != want:
        raise ProtocolError(
            f"ARCOS checksum mismatch: packet has {got:04X}, payload gives {want:04X}"
        )
    return payload


def _valid_packet_after(buf: bytearray) -> int | None:
    """Where the first complete, checksummed packet after offset 0 starts, or None."""
    at = buf.find(HEADER, 1)
    while at >= 0 and at + 3 <= len(buf):
        count = buf[at + 2]
        end = at + count + 3
        complete = MIN_COUNT <= count <= MAX_COUNT and end <= len(buf)
        got = (buf[end - 2] << 8) | buf[end - 1] if complete else -1
        if complete and got == checksum(bytes(buf[at + 3 : end - 2])):
            return at
        at = buf.find(HEADER, at + 1)
    return None


class Packetizer:
    """Cuts checksummed payloads out of a byte stream. Feed it whatever arrived.

    Counters say what was thrown away: `skipped_bytes` (noise between packets) and
    `bad_packets` (a header whose count or checksum did not hold up).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.skipped_bytes = 0
        self.bad_packets = 0
        self.good_packets = 0

    def feed(self, data: bytes) -> list[bytes]:
        """Add `data`; return the payloads of every complete, valid packet now available."""
        self._buf += data
        out: list[bytes] = []
        buf = self._buf
        while True:
            start = buf.find(HEADER)
            if start < 0:
                # Keep a trailing 0xFA: it may be the first half of a header.
                keep = 1 if buf.endswith(b"\xfa") else 0
                self.skipped_bytes += len(buf) - keep
                del buf[: len(buf) - keep]
                break
            if start:
                self.skipped_bytes += start
                del buf[:start]
            if len(buf) < 3:
                break
            count = buf[2]
            if not MIN_COUNT <= count <= MAX_COUNT:
                self._reject(buf)
                continue
            if len(buf) < count + 3:
                # Wait for the rest, unless a valid packet already follows inside what
                # this header claims: then the header was noise.
                later = _valid_packet_after(buf)
                if later is None:
                    break
                self.bad_packets += 1
                self.skipped_bytes += later
                del buf[:later]
                continue
            payload = bytes(buf[3 : count + 1])
            got = (buf[count + 1] << 8) | buf[count + 2]
            if got != checksum(payload):
                self._reject(buf)
                continue
            del buf[: count + 3]
            self.good_packets += 1
            out.append(payload)
        return out

    def _reject(self, buf: bytearray) -> None:
        # Drop only the false header byte: the real packet may start inside what we read.
        self.bad_packets += 1
        self.skipped_bytes += 1
        del buf[:1]

    def reset(self) -> None:
        """Forget any partial packet (after reopening the link)."""
        self._buf.clear()

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a packet."""
        return len(self._buf)
