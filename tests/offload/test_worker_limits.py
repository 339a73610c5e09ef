"""The worker's limits and refusals against bad or hostile frames (the wire audit): a frame
is checked before it is decoded or held, a refused frame leaves nothing behind, and replies
stay inside the client's header limit."""

from __future__ import annotations

import dataclasses
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from offload.codec import decode, encode, encode_image, pack
from offload.protocol import End, Frame
from offload.worker import Worker
from tests.offload.conftest import H, W, render


def _parts(sweep: str, seq: int, data: bytes, **kw: Any) -> list[bytes]:
    fields: dict[str, Any] = {
        "sweep_id": sweep,
        "seq": seq,
        "mode": "localise",
        "heading_deg": 7.0 + 10 * seq,
        "width": W,
        "height": H,
        "nbytes": len(data),
        **kw,
    }
    return encode(Frame(**fields), data)


def _learn(sweep: str, seq: int, heading: float, data: bytes, **kw: Any) -> list[bytes]:
    return _parts(sweep, seq, data, mode="learn", place="lab", visit="A", heading_deg=heading, **kw)


def _ask(w: Worker, parts: list[bytes]) -> Any:
    return decode([w.handle(parts)])[0]


@pytest.fixture
def worker(db_copy: Path) -> Iterator[Worker]:
    """A worker on a private copy of the taught database (kitchen/A, office/A)."""
    w = Worker(db_copy)
    try:
        yield w
    finally:
        w.close()


def _png_claiming(width: int, height: int) -> bytes:
    """A real 320x240 PNG whose IHDR is rewritten to claim width x height (CRC kept right)."""
    png = bytearray(encode_image(np.zeros((H, W, 3), np.uint8), "png"))
    png[16:24] = width.to_bytes(4, "big") + height.to_bytes(4, "big")
    png[29:33] = zlib.crc32(bytes(png[12:29])).to_bytes(4, "big")
    return bytes(png)


def test_png_bomb_is_refused_by_its_header_before_decoding(worker: Worker) -> None:
    """A small PNG whose IHDR claims 20000x20000 is bad_image naming that size, undecoded."""
    reply = _ask(worker, _parts("bomb", 0, _png_claiming(20000, 20000), encoding="png"))
    assert ("bad_image", "png header says 20000x20000, frame says 320x240") == (
        reply.code,
        reply.message,
    )


def test_frame_over_the_pixel_limit_is_too_large(worker: Worker) -> None:
    """A 2048x1536 frame (over the default 1920x1080 worth of pixels) is too_large, named."""
    jpeg = encode_image(np.zeros((1536, 2048, 3), np.uint8), "jpeg")
    reply = _ask(worker, _parts("big", 0, jpeg, width=2048, height=1536))
    assert ("too_large", "frame of 2048x1536 = 3145728 pixels > limit 2073600") == (
        reply.code,
        reply.message.split(" (")[0],
    )


def test_learn_frames_over_the_memory_budget_are_too_large(db_copy: Path) -> None:
    """Learn frames held across sweeps are bounded: a second sweep's frame past the budget
    is too_large."""
    ((h0, jpeg),) = render("living_A", [0.0])
    w = Worker(db_copy, max_learn_bytes=2 * len(jpeg) - 1)
    try:
        first = _ask(w, _learn("one", 0, h0, jpeg))
        second = _ask(w, _parts("two", 0, jpeg, mode="learn", place="hall", visit="A"))
    finally:
        w.close()
    assert ("stored", "too_large") == (first.kind, second.code)


def test_the_worker_takes_the_longest_sweep_robotd_sends(worker: Worker) -> None:
    """The frame limit of a sweep is the most frames robotd's settings allow, no more."""
    from robotd.settings import SweepSection

    (most,) = [m.le for m in SweepSection.model_fields["frames"].metadata if hasattr(m, "le")]
    assert most == worker.max_frames_per_sweep


def test_refused_seq0_frames_evict_no_sweep(db_copy: Path, query_frames: list) -> None:
    """Junk seq-0 frames under new ids leave the live sweep held (no eviction)."""
    w = Worker(db_copy, max_sweeps=2)
    try:
        _ask(w, _parts("robot", 0, query_frames[0][1]))
        for i in range(3):
            _ask(w, _parts(f"junk{i}", 0, b"\xff\xd8\xff junk"))
        reply = _ask(w, _parts("robot", 1, query_frames[1][1]))
    finally:
        w.close()
    assert ("decision", 2) == (reply.kind, reply.frame_count)


def test_a_refused_seq0_frame_leaves_no_sweep(worker: Worker) -> None:
    """The end of a sweep whose seq 0 was refused is unknown_sweep, not a final."""
    _ask(worker, _parts("junk", 0, b"\xff\xd8\xff junk"))
    reply = _ask(worker, [pack(End(sweep_id="junk", frame_count=0))])
    assert "unknown_sweep" == reply.code


@pytest.mark.parametrize("fmt", [".bmp", ".png", ".webp"])
def test_a_frame_not_in_its_declared_encoding_is_bad_image(
    worker: Worker, query_frames: list, fmt: str
) -> None:
    """Bytes of another format sent as jpeg are bad_image, no other decoder reached."""
    img = cv2.imdecode(np.frombuffer(query_frames[0][1], np.uint8), cv2.IMREAD_COLOR)
    data = cv2.imencode(fmt, img)[1].tobytes()
    reply = _ask(worker, _parts("fmt", 0, data))
    assert ("bad_image", "not a JPEG: its bytes do not start with FF D8 FF") == (
        reply.code,
        reply.message,
    )


def test_a_decision_names_at_most_the_best_50_places(tmp_path: Path, query_frames: list) -> None:
    """With 55 places a decision's scores and ranking hold the best 50, so every reply
    stays inside the client's header limit however many places are taught."""
    from vision.config import preset
    from vision.database import KeypointDB
    from vision.visits import prepare_visit

    cfg = preset("default")
    pv = prepare_visit("p", "A", render("kitchen_A", [0.0, 120.0, 240.0]), cfg)
    db = tmp_path / "many.sqlite"
    with KeypointDB(db) as k:
        k.write_visits([dataclasses.replace(pv, place=f"place-{i:02d}") for i in range(55)], cfg)
    w = Worker(db)
    try:
        reply = _ask(w, _parts("many", 0, query_frames[0][1]))
    finally:
        w.close()
    assert (50, 50) == (len(reply.ranking), len(reply.scores))


def test_a_robot_opening_sweeps_drops_its_own_not_another_robots(
    db_copy: Path, query_frames: list
) -> None:
    """At max_sweeps, a robot opening new sweeps evicts its own oldest, not another
    robot's live sweep (even where that one is the least recently used of all)."""
    w = Worker(db_copy, max_sweeps=2)
    try:
        w.handle(_parts("mine", 0, query_frames[0][1]), "robot-b")
        for i in range(3):
            w.handle(_parts(f"flood{i}", 0, query_frames[0][1]), "robot-a")
        mine = decode([w.handle(_parts("mine", 1, query_frames[1][1]), "robot-b")])[0]
        first = decode([w.handle(_parts("flood0", 1, query_frames[1][1]), "robot-a")])[0]
    finally:
        w.close()
    assert (("decision", 2), "unknown_sweep") == ((mine.kind, mine.frame_count), first.code)


def test_a_finished_sweep_is_dropped_before_a_live_one(db_copy: Path, query_frames: list) -> None:
    """At max_sweeps a finished sweep (kept only to answer its end again) is dropped before
    any live sweep, even the opener's own older one: no robot has to replay."""
    w = Worker(db_copy, max_sweeps=2)
    try:
        w.handle(_parts("live", 0, query_frames[0][1]), "robot-a")
        w.handle(_parts("done", 0, query_frames[0][1]), "robot-b")
        end = decode([w.handle([pack(End(sweep_id="done", frame_count=1))], "robot-b")])[0]
        w.handle(_parts("new", 0, query_frames[0][1]), "robot-a")
        live = decode([w.handle(_parts("live", 1, query_frames[1][1]), "robot-a")])[0]
        again = decode([w.handle([pack(End(sweep_id="done", frame_count=1))], "robot-b")])[0]
    finally:
        w.close()
    assert "final" == end.kind
    assert ("decision", 2) == (live.kind, live.frame_count)
    assert "unknown_sweep" == again.code  # the finished one went; a replay answers it
