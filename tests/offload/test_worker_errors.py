"""Bad input gets an error reply over a real socket, and the worker keeps serving."""

from __future__ import annotations

from pathlib import Path

import msgpack
import pytest

from offload.codec import decode, encode, pack
from offload.protocol import End, Frame
from tests.offload.conftest import H, W, dealer, request, thread_worker


def _frame(seq: int, data: bytes, **kw: object) -> list[bytes]:
    f = Frame(
        sweep_id=str(kw.pop("sweep_id", "s1")),
        seq=seq,
        mode="localise",
        heading_deg=7.0 + 10 * seq,
        width=W,
        height=H,
        nbytes=len(data),
        **kw,
    )  # type: ignore[arg-type]
    return encode(f, data)


def _with(header_change: dict, drop: tuple[str, ...] = (), jpeg: bytes = b"") -> list[bytes]:
    parts = _frame(0, jpeg)
    h = msgpack.unpackb(parts[0])
    h.update(header_change)
    for k in drop:
        del h[k]
    return [msgpack.packb(h), parts[1]]


@pytest.fixture(scope="module")
def worker(tmp_path_factory: pytest.TempPathFactory, taught_db: Path):  # type: ignore[no-untyped-def]
    """One worker for the whole module: every bad input goes to the same process."""
    db = tmp_path_factory.mktemp("w") / "db.sqlite"
    db.write_bytes(taught_db.read_bytes())
    with thread_worker(db, max_image_bytes=200_000, max_frames_per_sweep=3) as ep:
        yield ep


BAD = {
    "not_msgpack": lambda j: [b"\xc1\xc1\xc1", j],
    "not_a_map": lambda j: [msgpack.packb([1, 2, 3])],
    "wrong_version": lambda j: _with({"v": 99}, jpeg=j),
    "unknown_field": lambda j: _with({"colour": "red"}, jpeg=j),
    "missing_field": lambda j: _with({}, drop=("heading_deg",), jpeg=j),
    "wrong_type": lambda j: _with({"seq": "zero"}, jpeg=j),
    "too_large": lambda j: _frame(0, b"\xff" * 300_000),
    "bad_image": lambda j: _frame(0, b"\xff\xd8\xff not a jpeg at all"),
    "wrong_size": lambda j: _with({"width": W * 2}, jpeg=j),
    "unknown_sweep_frame": lambda j: _frame(5, j, sweep_id="never-seen"),
    "unknown_sweep_end": lambda j: [pack(End(sweep_id="never-seen", frame_count=3))],
    "three_parts": lambda j: [*_frame(0, j), b"extra"],
}
CODES = {
    "not_msgpack": "bad_message",
    "not_a_map": "bad_message",
    "wrong_version": "bad_version",
    "unknown_field": "bad_message",
    "missing_field": "bad_message",
    "wrong_type": "bad_message",
    "too_large": "too_large",
    "bad_image": "bad_image",
    "wrong_size": "bad_image",
    "unknown_sweep_frame": "unknown_sweep",
    "unknown_sweep_end": "unknown_sweep",
    "three_parts": "bad_message",
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_gets_error_reply(worker: str, query_frames: list, case: str) -> None:
    """Each kind of bad input is answered with its error code."""
    with dealer(worker) as s:
        reply = request(s, BAD[case](query_frames[0][1]))
    assert reply is not None
    msg, _ = decode(reply)
    assert ("error", CODES[case]) == (msg.kind, msg.code)  # type: ignore[union-attr]


def test_valid_sweep_after_bad_inputs(worker: str, query_frames: list) -> None:
    """After every bad input above, the same worker still answers a valid sweep."""
    with dealer(worker) as s:
        for make in BAD.values():
            assert request(s, make(query_frames[0][1])) is not None
        kinds = []
        for seq, (_, jpeg) in enumerate(query_frames[:3]):
            msg, _ = decode(request(s, _frame(seq, jpeg, sweep_id="good")) or [])
            kinds.append(msg.kind)
        final, _ = decode(request(s, [pack(End(sweep_id="good", frame_count=3))]) or [])
    assert (["decision"] * 3, "final", "kitchen") == (kinds, final.kind, final.decision.best_place)  # type: ignore[union-attr]


def test_repeated_seq_answers_same_reply(worker: str, query_frames: list) -> None:
    """A repeated (sweep, seq) is the same frame: the same reply bytes, counted once."""
    with dealer(worker) as s:
        first = request(s, _frame(0, query_frames[0][1], sweep_id="rep"))
        again = request(s, _frame(0, query_frames[0][1], sweep_id="rep"))
        nxt, _ = decode(request(s, _frame(1, query_frames[1][1], sweep_id="rep")) or [])
    assert (first, 2) == (again, nxt.frame_count)  # type: ignore[union-attr]


def test_gap_answers_out_of_order(worker: str, query_frames: list) -> None:
    """A seq beyond the next expected one says which seq to resend from."""
    with dealer(worker) as s:
        request(s, _frame(0, query_frames[0][1], sweep_id="gap"))
        msg, _ = decode(request(s, _frame(2, query_frames[2][1], sweep_id="gap")) or [])
    assert ("out_of_order", 1) == (msg.code, msg.expected_seq)  # type: ignore[union-attr]


def test_repeated_end_answers_same_final(worker: str, query_frames: list) -> None:
    """A second end for a finished sweep gets the identical final."""
    with dealer(worker) as s:
        request(s, _frame(0, query_frames[0][1], sweep_id="twice"))
        end = [pack(End(sweep_id="twice", frame_count=1))]
        assert request(s, end) == request(s, end)


def test_sweep_over_frame_limit_is_too_large(worker: str, query_frames: list) -> None:
    """A sweep longer than the worker's frame limit (3 here) is refused, bounding memory."""
    with dealer(worker) as s:
        for seq in range(3):
            request(s, _frame(seq, query_frames[seq][1], sweep_id="long"))
        msg, _ = decode(request(s, _frame(3, query_frames[3][1], sweep_id="long")) or [])
    assert "too_large" == msg.code  # type: ignore[union-attr]


REFUSED_UNREAD = {
    "too_large": lambda j: _frame(4, b"\xff" * 300_000, sweep_id="named"),
    "bad_version": lambda j: _with({"v": 99, "sweep_id": "named", "seq": 4}, jpeg=j),
    "bad_message": lambda j: _with({"colour": "red", "sweep_id": "named", "seq": 4}, jpeg=j),
}


@pytest.mark.parametrize("case", list(REFUSED_UNREAD))
def test_error_refused_unread_names_its_sweep_and_seq(
    worker: str, query_frames: list, case: str
) -> None:
    """A frame refused before its header is validated is answered with its sweep id and
    seq, so the client can match the error to the frame it sent."""
    with dealer(worker) as s:
        msg, _ = decode(request(s, REFUSED_UNREAD[case](query_frames[0][1])) or [])
    assert (case, "named", 4) == (msg.code, msg.sweep_id, msg.seq)  # type: ignore[union-attr]


def test_a_bool_seq_is_not_named_as_a_seq(worker: str, query_frames: list) -> None:
    """A msgpack true as seq is bad_message, its reply naming the sweep but no seq."""
    with dealer(worker) as s:
        reply = request(s, _with({"seq": True, "sweep_id": "boolseq"}, jpeg=query_frames[0][1]))
    msg, _ = decode(reply or [])
    assert ("bad_message", "boolseq", None) == (msg.code, msg.sweep_id, msg.seq)  # type: ignore[union-attr]


def test_a_new_frame_of_a_finished_sweep_is_a_conflict(worker: str, query_frames: list) -> None:
    """After its final, a sweep's next seq is sweep_conflict (use a new id), not out_of_order."""
    with dealer(worker) as s:
        request(s, _frame(0, query_frames[0][1], sweep_id="done"))
        request(s, [pack(End(sweep_id="done", frame_count=1))])
        msg, _ = decode(request(s, _frame(1, query_frames[1][1], sweep_id="done")) or [])
    assert ("sweep_conflict", "sweep done is finished; use a new sweep_id") == (
        msg.code,  # type: ignore[union-attr]
        msg.message,  # type: ignore[union-attr]
    )


def test_a_repeated_end_with_another_count_is_a_conflict(worker: str, query_frames: list) -> None:
    """An end of a finished sweep saying another frame count is refused, not the old final."""
    with dealer(worker) as s:
        request(s, _frame(0, query_frames[0][1], sweep_id="ended"))
        request(s, [pack(End(sweep_id="ended", frame_count=1))])
        msg, _ = decode(request(s, [pack(End(sweep_id="ended", frame_count=3))]) or [])
    assert ("error", "sweep_conflict") == (msg.kind, msg.code)  # type: ignore[union-attr]


def test_a_frame_of_another_kind_of_sweep_names_both(worker: str, query_frames: list) -> None:
    """A frame saying learn for a sweep begun as a localise is refused naming each as a lab
    would (a localise has no place or visit to show: not 'localise None/None')."""
    with dealer(worker) as s:
        request(s, _frame(0, query_frames[0][1], sweep_id="mixed"))
        bad = _frame(1, query_frames[1][1], sweep_id="mixed")
        h = msgpack.unpackb(bad[0])
        h.update(mode="learn", place="kitchen", visit="B")
        msg, _ = decode(request(s, [msgpack.packb(h), bad[1]]) or [])
    assert (
        "sweep_conflict",
        "sweep mixed is a localise; this frame says a learn of kitchen/B",
    ) == (msg.code, msg.message)  # type: ignore[union-attr]
