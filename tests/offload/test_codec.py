"""The wire codec: round trips, size limits, and garbage never crashing the reader."""

from __future__ import annotations

import contextlib

import cv2
import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from offload.codec import (
    MAX_HEADER_BYTES,
    WireError,
    decode,
    decode_image,
    encode,
    encode_image,
    image_size,
    pack,
    peek_ids,
)
from offload.protocol import (
    PROTOCOL_VERSION,
    DecisionMsg,
    End,
    Error,
    Final,
    Frame,
    Hello,
    Stored,
    Welcome,
)


def _frame(**kw: object) -> Frame:
    base = dict(
        sweep_id="s1",
        seq=0,
        mode="localise",
        heading_deg=10.0,
        width=4,
        height=2,
        nbytes=3,
        odometry=(1.0, 2.0, 3.0),
        capture_time=1.5,
    )
    return Frame(**{**base, **kw})  # type: ignore[arg-type]


@given(
    seq=st.integers(0, 100_000),
    heading=st.floats(-720, 720, allow_nan=False),
    image=st.binary(max_size=64),
    learn=st.booleans(),
)
@settings(max_examples=60, deadline=None)
def test_frame_round_trip(seq: int, heading: float, image: bytes, learn: bool) -> None:
    """A frame header and its image come back exactly as sent."""
    names = {"mode": "learn", "place": "kitchen", "visit": "A"} if learn else {}
    f = _frame(seq=seq, heading_deg=heading, nbytes=len(image), **names)
    assert (f, image) == decode(encode(f, image))


@pytest.mark.parametrize(
    "msg",
    [
        Hello(client="r1"),
        End(sweep_id="s1", frame_count=3),
        Welcome(worker="w", max_image_bytes=10, places=["a"]),
        Stored(sweep_id="s1", seq=2, worker="w", frames_stored=3),
        DecisionMsg(
            sweep_id="s1",
            seq=0,
            worker="w",
            frame_count=1,
            scores={"a": 1.0},
            ranking=["a"],
            best_place="a",
            ratio=None,
            status="not_yet",
            safe=False,
            confidence=0.0,
            heading_deg=None,
            agreement=0.84,
            view_deg=120.0,
            timings_ms={"match": 1.0},
        ),
        Final(sweep_id="s1", mode="learn", worker="w", frame_count=3, visit={"sets": 3}),
        Error(code="bad_image", message="x", sweep_id="s1", seq=1),
    ],
)
def test_message_round_trip(msg: object) -> None:
    """Every reply and request kind survives encode/decode unchanged."""
    assert (msg, None) == decode(encode(msg))  # type: ignore[arg-type]


@given(st.binary(max_size=200))
@settings(max_examples=300, deadline=None)
def test_garbage_header_only_raises_wire_error(data: bytes) -> None:
    """Arbitrary bytes give a WireError (or, by luck, a valid message), never another error."""
    with contextlib.suppress(WireError):
        decode([data])


_VALUES = st.one_of(
    st.integers(-(2**63), 2**63 - 1),
    st.text(max_size=8),
    st.none(),
    st.floats(),
    st.binary(max_size=8),
    st.lists(st.integers(0, 9), max_size=4),
)


@given(
    kind=st.sampled_from(["hello", "frame", "end", "welcome", "nope"]),
    obj=st.dictionaries(
        st.sampled_from(
            ["sweep_id", "seq", "mode", "heading_deg", "width", "height", "nbytes", "odometry", "x"]
        ),
        _VALUES,
    ),
)
@settings(max_examples=300, deadline=None)
def test_garbage_map_only_raises_wire_error(kind: str, obj: dict) -> None:
    """Arbitrary msgpack maps of this version are rejected with a WireError, never a crash."""
    with contextlib.suppress(WireError):
        decode(
            [msgpack.packb({**obj, "v": PROTOCOL_VERSION, "kind": kind}), b""], requests_only=True
        )


def _code(parts: list[bytes], **kw: object) -> str:
    with pytest.raises(WireError) as info:
        decode(parts, **kw)  # type: ignore[arg-type]
    return info.value.code


def test_not_msgpack_is_bad_message() -> None:
    """Bytes that are not msgpack are a bad_message."""
    assert "bad_message" == _code([b"\xc1\xc1 not msgpack"])


def test_a_header_msgpack_gives_no_reason_for_still_says_why() -> None:
    """0xc1, which no msgpack value starts with, raises a FormatError with no text: the
    error says what is wrong instead of ending at "header is not msgpack: "."""
    with pytest.raises(WireError) as info:
        decode([b"\xc1\xc1", b""])
    assert "header is not msgpack: a byte no msgpack value starts with (0xc1)" == str(info.value)


def test_wrong_version_is_bad_version() -> None:
    """A peer of version 1 (decisions without their evidence) is refused as bad_version
    before any field is looked at."""
    assert "bad_version" == _code([msgpack.packb({"v": 1, "kind": "hello"})])


def test_unknown_field_is_bad_message() -> None:
    """A field the schema does not have is refused."""
    assert "bad_message" == _code(
        [msgpack.packb({"v": PROTOCOL_VERSION, "kind": "hello", "colour": 1})]
    )


def test_missing_field_is_bad_message() -> None:
    """A frame without its seq is refused."""
    header = msgpack.unpackb(pack(_frame()))
    del header["seq"]
    assert "bad_message" == _code([msgpack.packb(header), b"abc"])


def test_image_over_limit_is_too_large() -> None:
    """An image part over the limit is refused before validation."""
    assert "too_large" == _code(encode(_frame(nbytes=100), b"x" * 100), max_image_bytes=99)


def test_header_over_limit_is_too_large() -> None:
    """A header over MAX_HEADER_BYTES is refused unread."""
    assert "too_large" == _code([b"\x00" * (MAX_HEADER_BYTES + 1)])


def test_non_string_map_key_is_bad_message() -> None:
    """strict_map_key: integer keys are refused."""
    assert "bad_message" == _code([msgpack.packb({1: 2})])


def test_reply_kind_refused_by_worker_side() -> None:
    """The worker side accepts requests only."""
    assert "bad_message" == _code(
        encode(Welcome(worker="w", max_image_bytes=1)), requests_only=True
    )


def test_wrong_part_count_is_bad_message() -> None:
    """A frame header without its image part is refused."""
    assert "bad_message" == _code(encode(_frame(), b"abc")[:1])


def test_jpeg_round_trip_keeps_size() -> None:
    """A JPEG decodes to the announced size as BGR."""
    img = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    assert (48, 64, 3) == decode_image(encode_image(img), "jpeg", 64, 48).shape


def test_raw_gray_round_trip_is_exact() -> None:
    """gray8 frames are the pixel bytes themselves."""
    img = np.arange(12, dtype=np.uint8).reshape(3, 4)
    assert img.tolist() == decode_image(encode_image(img, "gray8"), "gray8", 4, 3).tolist()


def test_undecodable_image_is_bad_image() -> None:
    """Bytes that are no JPEG are a bad_image."""
    with pytest.raises(WireError) as info:
        decode_image(b"\xff\xd8 not really", "jpeg", 4, 4)
    assert "bad_image" == info.value.code


def test_size_mismatch_is_bad_image() -> None:
    """A JPEG of another size than the header says is a bad_image."""
    data = encode_image(np.zeros((8, 8), np.uint8))
    with pytest.raises(WireError) as info:
        decode_image(data, "jpeg", 16, 8)
    assert "bad_image" == info.value.code


def _bad_image_message(data: bytes, encoding: str, width: int, height: int) -> str:
    with pytest.raises(WireError) as info:
        decode_image(data, encoding, width, height)
    assert "bad_image" == info.value.code
    return str(info.value)


def test_a_png_sent_as_jpeg_is_bad_image() -> None:
    """A PNG declared jpeg is refused by its magic bytes, not decoded by whatever sniffs it."""
    png = encode_image(np.zeros((8, 8, 3), np.uint8), "png")
    assert "not a JPEG: its bytes do not start with FF D8 FF" == _bad_image_message(
        png, "jpeg", 8, 8
    )


def test_a_jpeg_sent_as_png_is_bad_image() -> None:
    """A JPEG declared png is refused by the PNG signature."""
    jpeg = encode_image(np.zeros((8, 8, 3), np.uint8), "jpeg")
    assert "not a PNG: its bytes do not start with the signature" == _bad_image_message(
        jpeg, "png", 8, 8
    )


def test_a_jpeg_claiming_a_huge_size_is_refused_by_its_sof() -> None:
    """A small JPEG whose start of frame says 16000x16000 is refused before decoding."""
    jpeg = bytearray(encode_image(np.zeros((8, 8, 3), np.uint8), "jpeg"))
    sof = jpeg.index(b"\xff\xc0")
    jpeg[sof + 5 : sof + 9] = (16000).to_bytes(2, "big") * 2  # height, width
    assert "jpeg header says 16000x16000, frame says 8x8" == _bad_image_message(
        bytes(jpeg), "jpeg", 8, 8
    )


def test_a_progressive_jpeg_decodes() -> None:
    """A progressive JPEG's frame header (SOF2) is read like a baseline one's."""
    img = np.random.default_rng(1).integers(0, 255, (24, 40, 3), dtype=np.uint8)
    data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    assert (24, 40, 3) == decode_image(data, "jpeg", 40, 24).shape


@pytest.mark.parametrize(
    "header, expected",
    [
        ({"sweep_id": "s9", "seq": 3}, ("s9", 3)),
        ({"sweep_id": "s9", "seq": True}, ("s9", None)),
        ({"sweep_id": "not a sweep id!", "seq": -1}, (None, None)),
        ({"sweep_id": 7, "seq": 2.0}, (None, None)),
    ],
)
def test_peek_ids_reads_only_well_typed_ids(header: dict, expected: tuple) -> None:
    """The sweep id and seq peeked for an error reply are a valid id and a real int."""
    assert expected == peek_ids([msgpack.packb({"v": 2, "kind": "frame", **header})])


@given(st.binary(max_size=256))
@settings(max_examples=200, deadline=None)
def test_image_headers_of_garbage_only_raise_bad_image(data: bytes) -> None:
    """Reading a JPEG or PNG header out of any bytes gives a size or bad_image, nothing else."""
    for encoding, magic in (("jpeg", b"\xff\xd8\xff"), ("png", b"\x89PNG\r\n\x1a\n")):
        with contextlib.suppress(WireError):
            image_size(magic + data, encoding)
