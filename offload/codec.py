"""Pure codec between protocol models and ZeroMQ multipart messages, plus image coding.

A message is ``[header]`` or, for a frame, ``[header, image]``; the header is a msgpack map.
Unpacking is bounded (``max_buffer_size``, ``strict_map_key``) and never executes anything;
every failure is a `WireError` whose ``code`` is the protocol error code to answer with; a
header of another integer ``v`` is a `VersionMismatchError` carrying the peer's version, so
the worker can answer it in that version. A peer's own `bad_version` error is read whatever
its ``v`` (`VersionRefusal`): an older worker answers in its version, not ours.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any, cast

import cv2
import msgpack
import numpy as np
from pydantic import ValidationError

from offload.protocol import (
    KINDS,
    PROTOCOL_VERSION,
    REQUEST_KINDS,
    SWEEP_ID_RE,
    Error,
    ErrorCode,
    Frame,
    Message,
)
from robotd.errors import ProtocolError, field_errors
from vision.image_header import HeaderError, header_size

# a decision names at most MAX_WIRE_PLACES places (offload.worker_replies), so it stays far below
MAX_HEADER_BYTES = 64 * 1024
DEFAULT_MAX_IMAGE_BYTES = 4 * 1024 * 1024
_RAW_CHANNELS = {"gray8": 1, "bgr8": 3}


class WireError(ProtocolError):
    """A message that cannot be used; ``code`` is the protocol's error code."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(message)
        self.code: ErrorCode = code


class VersionMismatchError(WireError):
    """A header whose ``v`` is an integer other than PROTOCOL_VERSION: `peer_version`."""

    def __init__(self, peer_version: int) -> None:
        super().__init__(
            "bad_version", f"protocol version {peer_version}, this side speaks {PROTOCOL_VERSION}"
        )
        self.peer_version = peer_version


class VersionRefusal(Error):
    """A peer's `bad_version` error, read whatever its ``v`` (which is kept: the peer's, or
    ours where a newer peer answered in the requester's version, as ours does)."""

    v: int  # type: ignore[assignment]


# every worker since version 1 says "protocol version X, this side speaks Y"
_SPEAKS_RE = re.compile(r"\bspeaks (?:protocol )?(\d{1,9})\b")


def peer_version(refusal: Error) -> int | None:
    """The protocol version of the peer that sent `refusal` (a bad_version error): its
    header's ``v`` where that is not ours, else the version its message says it speaks;
    None where neither tells."""
    if refusal.v != PROTOCOL_VERSION:
        return refusal.v
    said = _SPEAKS_RE.search(refusal.message)
    return int(said.group(1)) if said else None


def _version_refusal(obj: dict[str, Any]) -> VersionRefusal:
    """A bad_version error header as VersionRefusal: the fields every version's error has,
    each dropped where mistyped, the rest ignored (a peer of another version may add some)."""

    def typed(key: str, kind: type) -> Any:
        value = obj.get(key)
        return value if type(value) is kind else None  # `is`: a msgpack bool is no int

    version = obj.get("v")
    return VersionRefusal(
        v=version if type(version) is int else PROTOCOL_VERSION,
        code="bad_version",
        message=(typed("message", str) or "")[:MAX_HEADER_BYTES],
        sweep_id=typed("sweep_id", str),
        seq=typed("seq", int),
        worker=typed("worker", str) or "",
    )


def pack(msg: Message) -> bytes:
    """The msgpack header of `msg` (no image)."""
    return cast(bytes, msgpack.packb(msg.model_dump(mode="python"), use_bin_type=True))


def encode(msg: Message, image: bytes | None = None) -> list[bytes]:
    """`msg` as ZeroMQ parts: ``[header]`` or ``[header, image]`` for a frame."""
    if isinstance(msg, Frame):
        if image is None or len(image) != msg.nbytes:
            raise ValueError("a frame needs its image part, of nbytes bytes")
        return [pack(msg), image]
    if image is not None:
        raise ValueError(f"a {msg.kind} message has no image part")
    return [pack(msg)]


def unpack_header(data: bytes) -> dict[str, Any]:
    """The header as a dict, bounded; raises WireError(bad_message | too_large)."""
    if len(data) > MAX_HEADER_BYTES:
        raise WireError("too_large", f"header of {len(data)} bytes > {MAX_HEADER_BYTES}")
    try:
        # The length check above bounds everything unpackb allocates (its str/bin/array
        # limits default to the input's length); strict_map_key refuses non-string keys.
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as err:  # msgpack raises several unrelated types for garbage
        # msgpack's FormatError (a byte 0xc1, which no value starts with) has no text
        why = str(err) or "a byte no msgpack value starts with (0xc1)"
        raise WireError("bad_message", f"header is not msgpack: {why}") from err
    if not isinstance(obj, dict):
        raise WireError("bad_message", f"header is a msgpack {type(obj).__name__}, not a map")
    return obj


def peek_ids(parts: Sequence[bytes]) -> tuple[str | None, int | None]:
    """The (sweep_id, seq) a request names, read from its raw header where it can be,
    for an error reply to a message `decode` refused: None for each that is absent,
    mistyped (a msgpack bool is no seq), not a sweep id, or where the header is over
    MAX_HEADER_BYTES or not a msgpack map. Never raises."""
    try:
        obj = unpack_header(parts[0])
    except (WireError, IndexError):
        return None, None
    sweep_id, seq = obj.get("sweep_id"), obj.get("seq")
    ok_id = type(sweep_id) is str and SWEEP_ID_RE.match(sweep_id) is not None
    # `type() is int`: a msgpack true unpacks as True, an int to isinstance
    ok_seq = type(seq) is int and 0 <= seq <= 100_000
    return (sweep_id if ok_id else None), (seq if ok_seq else None)


def decode(
    parts: Sequence[bytes],
    *,
    max_image_bytes: int = DEFAULT_MAX_IMAGE_BYTES,
    requests_only: bool = False,
) -> tuple[Message, bytes | None]:
    """Parse ZeroMQ parts into (message, image or None).

    Raises WireError with code bad_message, bad_version or too_large; for a ``v`` that is
    another integer, VersionMismatchError (a bad_version with the peer's version). With
    `requests_only` (the worker side) only hello, frame and end are accepted; without it, a
    peer's bad_version error is a VersionRefusal whatever its ``v``.
    """
    if not parts:
        raise WireError("bad_message", "empty message")
    obj = unpack_header(parts[0])
    version, kind = obj.get("v"), obj.get("kind")
    if not requests_only and kind == "error" and obj.get("code") == "bad_version":
        if len(parts) != 1:
            raise WireError("bad_message", f"an error message has 1 part(s), got {len(parts)}")
        return _version_refusal(obj), None
    if type(version) is int and version != PROTOCOL_VERSION:
        raise VersionMismatchError(version)
    if version != PROTOCOL_VERSION:
        raise WireError(
            "bad_version", f"protocol version {version!r}, this side speaks {PROTOCOL_VERSION}"
        )
    allowed = REQUEST_KINDS if requests_only else KINDS.keys()
    if not isinstance(kind, str) or kind not in allowed:
        raise WireError("bad_message", f"unknown kind {kind!r}; expected one of {sorted(allowed)}")
    want_parts = 2 if kind == "frame" else 1
    if len(parts) != want_parts:
        raise WireError(
            "bad_message", f"a {kind} message has {want_parts} part(s), got {len(parts)}"
        )
    image = parts[1] if kind == "frame" else None
    if image is not None and len(image) > max_image_bytes:
        raise WireError("too_large", f"image of {len(image)} bytes > limit {max_image_bytes}")
    try:
        msg: Message = KINDS[kind].model_validate(obj)  # type: ignore[assignment]
    except ValidationError as err:
        raise WireError("bad_message", field_errors(err)) from err
    if isinstance(msg, Frame) and image is not None and msg.nbytes != len(image):
        raise WireError("bad_message", f"nbytes {msg.nbytes} but image part has {len(image)}")
    return msg, image


# --- images ---------------------------------------------------------------------------
def encode_image(image: np.ndarray, encoding: str = "jpeg", quality: int = 90) -> bytes:
    """Encode a BGR or gray uint8 image; raw encodings are the pixel bytes as they are."""
    if encoding in _RAW_CHANNELS:
        channels = 1 if image.ndim == 2 else image.shape[2]
        if channels != _RAW_CHANNELS[encoding]:
            raise ValueError(f"{encoding} needs {_RAW_CHANNELS[encoding]} channel(s)")
        return np.ascontiguousarray(image, dtype=np.uint8).tobytes()
    ext, params = {
        "jpeg": (".jpg", [cv2.IMWRITE_JPEG_QUALITY, quality]),
        "png": (".png", [cv2.IMWRITE_PNG_COMPRESSION, 1]),
    }[encoding]
    ok, buf = cv2.imencode(ext, image, params)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {image.shape} image as {encoding}")
    return buf.tobytes()


def image_size(data: bytes, encoding: str) -> tuple[int, int]:
    """(width, height) as a JPEG's start of frame or a PNG's IHDR says, read from a few
    bytes without decoding anything (vision.image_header). Raises WireError("bad_image")
    for bytes that are not of `encoding` (checked by its magic bytes) or whose header
    cannot be read."""
    try:
        return header_size(data, encoding)
    except HeaderError as err:
        raise WireError("bad_image", str(err)) from None


def decode_image(data: bytes, encoding: str, width: int, height: int) -> np.ndarray:
    """Decode image bytes to a uint8 BGR/gray array of the announced size.

    A JPEG or PNG is checked before it is decoded: its magic bytes must be the declared
    encoding's (no other OpenCV decoder is reached) and the size in its own header must be
    `width` x `height`, so a small file claiming a huge picture is refused unread.
    Raises WireError("bad_image") when the bytes are not of `encoding`, do not decode, or
    the size differs.
    """
    if encoding in _RAW_CHANNELS:
        channels = _RAW_CHANNELS[encoding]
        if len(data) != width * height * channels:
            raise WireError(
                "bad_image", f"{encoding} {width}x{height} needs {width * height * channels} bytes"
            )
        shape = (height, width) if channels == 1 else (height, width, channels)
        return np.frombuffer(data, dtype=np.uint8).reshape(shape)
    said = image_size(data, encoding)
    if said != (width, height):
        raise WireError(
            "bad_image", f"{encoding} header says {said[0]}x{said[1]}, frame says {width}x{height}"
        )
    # IMREAD_COLOR as vision.extract.decode does, so a frame scores exactly as the
    # same bytes did when they were taught (gray JPEGs decode a little differently).
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise WireError("bad_image", f"{len(data)} bytes do not decode as {encoding}")
    if (img.shape[1], img.shape[0]) != (width, height):
        raise WireError(
            "bad_image", f"decoded {img.shape[1]}x{img.shape[0]}, header says {width}x{height}"
        )
    return img
