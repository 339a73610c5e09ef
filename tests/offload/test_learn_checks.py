"""Learn sweeps checked as their frames arrive: a visit already stored, a heading twice,
refusals kept, a locked database, and frames extracted before the end."""

from __future__ import annotations

import json
import shutil
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from offload.codec import decode, encode, pack
from offload.protocol import End, Frame, Hello
from offload.worker import Worker
from tests.offload.conftest import H, W, render
from tests.vision.conftest import damage

Frames = list[tuple[float, bytes]]


def _frame(sweep: str, seq: int, heading: float, data: bytes, visit: str = "A") -> list[bytes]:
    f = Frame(
        sweep_id=sweep,
        seq=seq,
        mode="learn",
        place="lab",
        visit=visit,
        heading_deg=heading,
        width=W,
        height=H,
        nbytes=len(data),
    )
    return encode(f, data)


def _ask(w: Worker, parts: list[bytes]) -> Any:
    return decode([w.handle(parts)])[0]


def _send(w: Worker, sweep: str, frames: Frames) -> list[Any]:
    """Every frame of a learn of lab/A; the replies."""
    return [_ask(w, _frame(sweep, seq, h, d)) for seq, (h, d) in enumerate(frames)]


def _end(w: Worker, sweep: str, count: int) -> Any:
    return _ask(w, [pack(End(sweep_id=sweep, frame_count=count))])


@pytest.fixture(scope="module")
def lab() -> Frames:
    """Six views of the living room, 30 deg apart."""
    return render("living_A", [30.0 * i for i in range(6)])


@pytest.fixture(scope="module")
def other() -> Frames:
    """Six views of the bedroom at the same headings."""
    return render("bedroom_A", [30.0 * i for i in range(6)])


@pytest.fixture
def worker(tmp_path: Path) -> Iterator[Worker]:
    """A worker on a database of its own (empty at first)."""
    w = Worker(tmp_path / "db.sqlite")
    try:
        yield w
    finally:
        w.close()


@pytest.fixture
def taught(worker: Worker, lab: Frames) -> Worker:
    """The worker, lab/A learned through it from `lab`."""
    _send(worker, "teach-1", lab)
    assert "final" == _end(worker, "teach-1", len(lab)).kind
    return worker


def test_a_sweep_differing_from_the_stored_visit_after_frame_0_is_refused_there(
    taught: Worker, lab: Frames, other: Frames
) -> None:
    """Another sweep of lab/A with the same frame 0 is refused at the first frame that
    differs, not answered already_stored."""
    replies = _send(taught, "teach-2", [lab[0], *other[1:]])
    assert (["stored", "error"], "db_error", 1) == (
        [r.kind for r in replies[:2]],
        replies[1].code,
        replies[1].seq,
    )


def test_part_of_the_stored_sweep_again_is_refused_at_its_end(taught: Worker, lab: Frames) -> None:
    """A sweep of only the first frames of the stored visit is not the stored sweep: its
    end is db_error 'already in ... remove it first'."""
    _send(taught, "teach-2", lab[:3])
    reply = _end(taught, "teach-2", 3)
    assert ("db_error", True) == (reply.code, "is already in" in reply.message)


def test_the_whole_stored_sweep_again_is_already_stored(taught: Worker, lab: Frames) -> None:
    """The stored sweep replayed under another id (its reply lost) is already_stored."""
    _send(taught, "teach-2", lab)
    assert (True, 6) == (
        _end(taught, "teach-2", 6).visit["already_stored"],
        taught.db.stats().sets,
    )


def test_a_heading_twice_is_refused_at_its_frame(worker: Worker, lab: Frames) -> None:
    """A learn sending heading 0 again at seq 2 is refused at seq 2, not at its end."""
    replies = _send(worker, "twice", [lab[0], lab[1], lab[0]])
    assert ("db_error", 2, "heading 0 appears twice (seq 0 and 2)") == (
        replies[2].code,
        replies[2].seq,
        replies[2].message.split(": ", 1)[1],
    )


def test_a_refused_learn_is_answered_its_refusal_again(worker: Worker, lab: Frames) -> None:
    """After a refusal at a frame, the sweep's end gets the same refusal, nothing computed."""
    refused = _send(worker, "twice", [lab[0], lab[1], lab[0]])[2]
    again = _end(worker, "twice", 3)
    assert (refused.code, refused.message) == (again.code, again.message)


def test_a_refused_end_is_not_computed_again(
    worker: Worker, tmp_path: Path, lab: Frames, other: Frames
) -> None:
    """A learn whose end was refused (its visit stored by another process meanwhile) gets
    the refusal again, even once the visit is removed: the sweep is not recomputed."""
    from vision.config import preset
    from vision.database import KeypointDB

    _send(worker, "late", lab)
    with KeypointDB(worker.db.path) as db:
        db.add_visit("lab", "A", other, config=preset("default"))
    first = _end(worker, "late", 6)
    with KeypointDB(worker.db.path) as db:
        db.remove(["lab/A"])
    assert ("db_error", first.message) == (first.code, _end(worker, "late", 6).message)


def test_a_locked_database_at_the_end_is_busy_and_the_sweep_kept(
    tmp_path: Path, lab: Frames, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A write lock held elsewhere at a learn's end answers busy; the same end once it is
    gone stores the visit whole."""
    import vision.db_file

    monkeypatch.setattr(vision.db_file, "BUSY_TIMEOUT_S", 0.2)
    db = tmp_path / "db.sqlite"
    w = Worker(db)
    other = sqlite3.connect(db, isolation_level=None)
    try:
        _send(w, "teach", lab)
        other.execute("BEGIN IMMEDIATE")
        busy = _end(w, "teach", 6)
        other.execute("ROLLBACK")
        final = _end(w, "teach", 6)
    finally:
        other.close()
        w.close()
    assert ("busy", "final", 6) == (busy.code, final.kind, final.visit["sets"])


def test_a_learn_into_a_damaged_database_answers_db_error_naming_it_and_serves_on(
    tmp_path: Path, lab: Frames
) -> None:
    """Damaged frames, which a start does not read: the learn's write meets the damage
    and answers db_error saying so (not `internal`), and the worker answers on."""
    db = tmp_path / "db.sqlite"
    first = Worker(db)
    try:
        _send(first, "teach", lab)
        assert "final" == _end(first, "teach", 6).kind
    finally:
        first.close()
    damage(db, "frames")
    w = Worker(db)
    try:
        frames = [_ask(w, _frame("b", seq, h, d, visit="B")) for seq, (h, d) in enumerate(lab)]
        reply = _end(w, "b", 6)
        welcome = _ask(w, [pack(Hello())])
    finally:
        w.close()
    assert ["stored"] * 6 == [f.kind for f in frames]
    assert ("db_error", True) == (
        reply.code,
        reply.message.startswith(
            f"the keypoint database {db} is damaged (SQLite: database disk image is malformed)"
        ),
    )
    assert ["lab"] == welcome.places


def test_a_learn_end_extracts_nothing(
    worker: Worker, lab: Frames, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A learn's frames are extracted as they arrive, so its end does not extract them."""
    import vision.extract
    import vision.visits

    _send(worker, "teach", lab)

    def refuse(*_: object) -> None:
        raise AssertionError("extracted at the end")

    monkeypatch.setattr(vision.extract, "extract", refuse)
    monkeypatch.setattr(vision.visits, "extract", refuse)
    assert ("final", 6) == (_end(worker, "teach", 6).kind, worker.db.stats().sets)


def test_a_learn_stores_what_add_visit_stores(worker: Worker, tmp_path: Path, lab: Frames) -> None:
    """Extracted frame by frame, a learn stores the visit vision's add_visit stores: the
    same keypoints kept, measured headings and camera."""
    from vision.database import KeypointDB

    _send(worker, "teach", lab)
    learned = _end(worker, "teach", 6).visit
    with KeypointDB(tmp_path / "direct.sqlite") as db:
        direct = db.add_visit("lab", "A", lab, config=worker.config).model_dump()
        heads = [r.measured_heading_deg for r in db.sets(worker.config.votes.hfov_deg)]
    keys = ("sets", "keypoints", "keypoints_pruned", "camera_hfov_deg", "camera_hfov_closed")
    assert ({k: direct[k] for k in keys}, heads) == (
        {k: learned[k] for k in keys},
        [r.measured_heading_deg for r in worker.db.sets(worker.config.votes.hfov_deg)],
    )


_READ_ONLY_LEARN = """
import json, sys
from pathlib import Path
from offload.worker import Worker
from tests.offload.test_learn_checks import _ask, _frame
frame = Path(sys.argv[2]).read_bytes()
w = Worker(sys.argv[1])
new, again = _frame("new", 0, 0.0, frame, visit="B"), _frame("again", 0, 0.0, frame)
replies = [_ask(w, new), _ask(w, again)]
print(json.dumps([[r.kind, getattr(r, "code", None), getattr(r, "message", "")] for r in replies]))
"""


def test_a_learn_on_a_read_only_database_is_refused_at_its_first_frame(
    taught: Worker, lab: Frames, tmp_path: Path
) -> None:
    """A worker serving a file on a read-only mount refuses a new visit's learn at seq 0
    (not after the robot turned all the way), naming the file; the stored visit's replay is
    still answered."""
    if shutil.which("unshare") is None:
        pytest.skip("no unshare for a private read-only mount")
    taught.close()
    ro = tmp_path / "ro"
    ro.mkdir()
    shutil.copy(taught.db.path, ro / "db.sqlite")
    (tmp_path / "frame.jpg").write_bytes(lab[0][1])
    root = Path(__file__).resolve().parents[2]
    script = (
        f"mount --bind '{ro}' '{ro}' && mount -o remount,bind,ro '{ro}' && exec '{sys.executable}'"
        f" -c '{_READ_ONLY_LEARN}' '{ro / 'db.sqlite'}' '{tmp_path / 'frame.jpg'}'"
    )
    run = subprocess.run(
        ["unshare", "-rm", "sh", "-c", script],
        capture_output=True,
        text=True,
        cwd=root,
        timeout=120,
    )
    if "mount" in run.stderr and run.returncode != 0:
        pytest.skip(f"no private read-only mount here: {run.stderr.strip()}")
    assert 0 == run.returncode, run.stderr
    (kind, code, message), (again, _, _) = json.loads(run.stdout.splitlines()[-1])
    want = f"cannot learn lab/B: {ro / 'db.sqlite'} is read-only here"
    assert ("error", "db_error", True, "stored") == (kind, code, want in message, again), message


def _ask_as(w: Worker, peer: str, parts: list[bytes]) -> Any:
    return decode([w.handle(parts, peer=peer)])[0]


def test_a_visit_another_robot_is_teaching_is_refused_at_the_first_frame(
    worker: Worker, lab: Frames
) -> None:
    """Robot B starts learning lab/A while robot A (another CURVE key) is teaching it:
    refused at its first frame, naming A's sweep, instead of at its end after the whole
    turn (the first to end stores the visit). A's learn goes on and is stored."""
    first = [
        _ask_as(worker, "key-A", _frame("a-1", seq, h, d)) for seq, (h, d) in enumerate(lab[:2])
    ]
    h, d = lab[0]
    second = _ask_as(worker, "key-B", _frame("b-1", 0, h, d))
    for seq, (h, d) in enumerate(lab[2:], start=2):
        assert "stored" == _ask_as(worker, "key-A", _frame("a-1", seq, h, d)).kind
    end = _ask_as(worker, "key-A", [pack(End(sweep_id="a-1", frame_count=len(lab)))])
    assert (["stored", "stored"], "error", "db_error", "final") == (
        [r.kind for r in first],
        second.kind,
        second.code,
        end.kind,
    )
    assert "lab/A is being taught right now by another robot (its sweep a-1)" in second.message


def test_without_curve_robots_are_not_told_apart_and_the_second_end_is_refused(
    worker: Worker, lab: Frames, other: Frames
) -> None:
    """Without CURVE every robot is the peer "": a second learn of the visit is not refused
    at its first frame (it may be the same robot's), and the second to end (other frames)
    is told the visit is taken, as before."""
    sweeps = {"a-1": lab, "b-1": other}
    for sweep, frames in sweeps.items():
        h, d = frames[0]
        assert "stored" == _ask_as(worker, "", _frame(sweep, 0, h, d)).kind
    for sweep, frames in sweeps.items():
        for seq, (h, d) in enumerate(frames[1:], start=1):
            _ask_as(worker, "", _frame(sweep, seq, h, d))
    ends = [_end(worker, s, len(lab)) for s in sweeps]
    assert (["final", "error"], True) == (
        [e.kind for e in ends],
        "lab/A" in ends[1].message and "remove it first" in ends[1].message,
    ), ends
