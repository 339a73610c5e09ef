"""A JPEG's or PNG's size as its own header says, read from its bytes without decoding:
the worker checks a frame's announced size by it before OpenCV sees the bytes
(offload.codec), and a dataset's frames are sized by it before anything is extracted
(vision.dataset.frame_size). One reader for both, so the two cannot disagree."""

from __future__ import annotations

import struct

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"
JPEG_MAGIC = b"\xff\xd8\xff"
JPEG_END = b"\xff\xd9"
# JPEG start-of-frame markers (every coding process; not DHT C4, JPG C8, DAC CC)
_SOF = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})
# a real JPEG has a dozen segments before its SOF; garbage made of tiny ones is not read on
_MAX_JPEG_SEGMENTS = 256


class HeaderError(ValueError):
    """Bytes that are not of the encoding, or whose header cannot be read: why."""


def header_size(data: bytes, encoding: str, upright: bool = False) -> tuple[int, int]:
    """(width, height) as a JPEG's start of frame or a PNG's IHDR says; with `upright`, a
    JPEG's as it decodes (its EXIF orientation 5-8 turning it a quarter, as OpenCV's
    IMREAD_COLOR does). HeaderError saying why for bytes not of `encoding` (its magic bytes)
    or whose header cannot be read; ValueError for an encoding neither."""
    if encoding == "png":
        if not data.startswith(PNG_SIGNATURE):
            raise HeaderError("not a PNG: its bytes do not start with the signature")
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise HeaderError("PNG without an IHDR chunk first")
        width, height = struct.unpack(">II", data[16:24])
        return width, height
    if encoding != "jpeg":
        raise ValueError(f"image_size reads jpeg or png, not {encoding}")
    if not data.startswith(JPEG_MAGIC):
        raise HeaderError("not a JPEG: its bytes do not start with FF D8 FF")
    pos, turned = 2, False
    for _ in range(_MAX_JPEG_SEGMENTS):
        if pos >= len(data) or data[pos] != 0xFF:  # not at a marker: not a JPEG after all
            break
        while pos < len(data) and data[pos] == 0xFF:  # the marker, after any fill bytes
            pos += 1
        if pos >= len(data):
            break
        marker = data[pos]
        pos += 1
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # no length follows
            continue
        if marker in (0xD9, 0xDA):  # end of image, or scan data before any frame header
            break
        if pos + 2 > len(data):
            break
        (length,) = struct.unpack(">H", data[pos : pos + 2])
        if marker in _SOF:
            if length < 7 or pos + 7 > len(data):
                break
            height, width = struct.unpack(">HH", data[pos + 3 : pos + 7])
            return (height, width) if turned else (width, height)
        if length < 2:
            break
        if upright and marker == 0xE1:  # APP1: EXIF, whose orientation 5-8 turns a quarter
            turned = turned or _exif_orientation(data[pos + 2 : pos + length]) in (5, 6, 7, 8)
        pos += length
    raise HeaderError("JPEG without a readable frame header (SOF) before its scan")


def _exif_orientation(app1: bytes) -> int | None:
    """The Orientation (0x0112) of an APP1 segment's EXIF IFD0, where it holds one."""
    if not app1.startswith(b"Exif\x00\x00") or len(app1) < 14:
        return None
    tiff = app1[6:]
    order = {b"II": "<", b"MM": ">"}.get(tiff[:2])
    if order is None:
        return None
    (ifd,) = struct.unpack(order + "I", tiff[4:8])
    if ifd + 2 > len(tiff):
        return None
    (count,) = struct.unpack(order + "H", tiff[ifd : ifd + 2])
    for k in range(count):
        at = ifd + 2 + 12 * k
        if at + 12 > len(tiff):
            return None
        tag, _, _, value = struct.unpack(order + "HHIH", tiff[at : at + 10])
        if tag == 0x0112:
            return int(value)
    return None
