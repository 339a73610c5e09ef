"""Learn sweeps: one transaction at the end, idempotent across retries, replays and restarts."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import zmq

from offload.client import OffloadClient
from offload.codec import decode, encode, pack
from offload.protocol import End, Frame
from tests.offload.conftest import H, W, dealer, free_port, kill, request, spawn, wait_welcome
from vision.heading import wrap180


def _sweep_parts(sweep: str, frames: list, mode: str, **names: str) -> list:
    """A whole sweep's requests: a frame each (a learn's with its place and visit), then
    the end."""
    out = [
        encode(
            Frame(
                sweep_id=sweep,
                seq=seq,
                mode=mode,
                heading_deg=h,
                width=W,
                height=H,
                nbytes=len(jpeg),
                **names,
            ),
            jpeg,
        )
        for seq, (h, jpeg) in enumerate(frames)
    ]
    return [*out, [pack(End(sweep_id=sweep, frame_count=len(frames)))]]


def _learn_parts(sweep: str, frames: list, place: str = "lab", visit: str = "A") -> list:
    return _sweep_parts(sweep, frames, "learn", place=place, visit=visit)


def _final(sock: zmq.Socket, parts: list, timeout_s: float = 60.0) -> Any:
    """Send a sweep's requests; the final answer to its end."""
    for p in parts:
        reply = request(sock, p, timeout_s=timeout_s)
    return decode(reply or [])[0]


def _stats(db: Path) -> tuple[int, int]:
    from vision.database import KeypointDB

    with KeypointDB(db) as kdb:
        st = kdb.stats()
    return st.visits, st.sets


def test_replayed_learn_sweep_is_stored_once(tmp_path: Path, learn_frames: dict) -> None:
    """The same learn sweep sent to a second worker on the same database is not stored twice."""
    from tests.offload.conftest import thread_worker

    frames = learn_frames["office"][:6]
    db = tmp_path / "db.sqlite"
    finals = []
    for _ in range(2):  # two workers in turn: the second one never saw the first's sweep
        with thread_worker(db) as ep, dealer(ep) as s:
            finals.append(_final(s, _learn_parts("teach-1", frames), timeout_s=30))
    assert ((1, 6), [None, True]) == (
        _stats(db),
        [
            f.visit.get("already_stored")  # type: ignore[union-attr]
            for f in finals
        ],
    )


def test_other_sweep_for_taught_visit_is_refused(tmp_path: Path, learn_frames: dict) -> None:
    """A different sweep claiming an existing place/visit gets db_error at its first
    frame, not an overwrite."""
    from tests.offload.conftest import thread_worker

    db = tmp_path / "db.sqlite"
    with thread_worker(db) as ep, dealer(ep) as s:
        _final(s, _learn_parts("teach-1", learn_frames["office"][:6]), timeout_s=30)
        parts = _learn_parts("teach-2", learn_frames["kitchen"][:6], place="lab")
        msg = _final(s, parts[:1], timeout_s=30)
    assert ("error", "db_error", 0, (1, 6)) == (msg.kind, msg.code, msg.seq, _stats(db))  # type: ignore[union-attr]


def test_learn_survives_worker_restart(tmp_path: Path, learn_frames: dict) -> None:
    """A worker killed mid-learn-sweep and restarted: the visit is stored whole, once."""
    db = tmp_path / "db.sqlite"
    ep = f"tcp://127.0.0.1:{free_port()}"
    args = ["serve", "--db", str(db), "--bind", ep, "--insecure"]
    procs = [spawn(args, tmp_path / "w1.log")]
    frames = learn_frames["office"]
    try:
        wait_welcome(ep)
        with OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=1.0, retries=30) as c:
            c.start_sweep("teach", "learn", "office", "A")
            for seq, (h, jpeg) in enumerate(frames):
                c.send_frame("teach", seq, h, None, jpeg, W, H)
                if seq == 10:
                    assert c.decision_for("teach", seq, 30) is not None
                    kill(procs[0])
                    procs.append(spawn(args, tmp_path / "w2.log"))
            final = c.end_sweep("teach", timeout_s=60)
    finally:
        for p in procs:
            kill(p)
    assert (36, (1, 36)) == (final.visit["sets"], _stats(db))  # type: ignore[index]


def _views(hfov: float, offset_deg: float = 0.0, pano: str = "office_A") -> list:
    """A sweep of 36 frames of a demo panorama through a camera of `hfov`, the robot's
    odometry 0 pointing at the panorama's `offset_deg`."""
    import cv2

    from hal.world.equirect import render_view
    from offload.codec import encode_image
    from tests.offload.conftest import PANOS

    image = cv2.imread(str(PANOS / f"{pano}.jpg"))
    return [
        (float(h), encode_image(render_view(image, h + offset_deg, W, H, hfov), "jpeg"))
        for h in range(0, 360, 10)
    ]


def test_a_worker_reads_its_sweeps_at_the_field_of_view_they_measured(tmp_path: Path) -> None:
    """Taught by a 60 deg camera, a worker not told its camera (`default`) adopts the 60
    deg its learn measured, at once and when started again on the database, and its
    heading is then right where told 48.8 it is degrees off; a second camera's sweep
    (48.8) puts it back on the configured field of view."""
    from offload.worker import Worker
    from tests.offload.conftest import thread_worker
    from vision.config import preset

    db = tmp_path / "db.sqlite"
    query = _views(60.0, offset_deg=30.0)  # its last frame points at 350 + 30 = 20 deg
    errors = {}
    with thread_worker(db) as ep, dealer(ep) as s:
        wide = _final(s, _learn_parts("teach-wide", _views(60.0), place="office")).visit
        final = _final(s, _sweep_parts("where", query, "localise")).decision
        errors["adopted"] = abs(wrap180(final.heading_deg - 20.0))
    assert abs(wide["adopted_hfov_deg"] - 60.0) < 0.5 and not wide["camera_differs"]
    assert wide["adopted_hfov_deg"] == wide["assumed_hfov_deg"]
    again = Worker(db)
    try:
        assert wide["adopted_hfov_deg"] == again.config.votes.hfov_deg
        assert again.config.name.startswith("default+votes.hfov_deg=")
        # the visit's headings stored at the adopted field of view: read, not measured
        sets = again.db.sets(again.config.votes.hfov_deg)
        assert all(r.measured_heading_deg is not None for r in sets)
    finally:
        again.close()
    told = preset("default+votes.hfov_deg=48.8")
    with thread_worker(db, config=told, camera_auto=False) as ep, dealer(ep) as s:
        final = _final(s, _sweep_parts("where-told", query, "localise")).decision
        errors["told 48.8"] = abs(wrap180(final.heading_deg - 20.0))
    assert errors["adopted"] < 1.0 < 3.0 < errors["told 48.8"], errors
    with thread_worker(db) as ep, dealer(ep) as s:
        usual = _final(s, _learn_parts("teach-usual", _views(48.8), place="usual")).visit
    # two cameras: the configured field of view, nothing adopted
    assert (48.8, None) == (usual["assumed_hfov_deg"], usual.get("adopted_hfov_deg"))


def test_a_worker_starts_on_a_locked_file_without_storing_its_adopted_headings(
    tmp_path: Path,
) -> None:
    """The headings at an adopted field of view are only a cache: a worker started while
    another process holds the file's write lock starts at once at that field of view
    (measured, not read), and stores them at a later start (before, it waited 5 s for the
    lock and failed)."""
    import sqlite3
    import time

    from offload.worker import Worker
    from tests.offload.conftest import thread_worker
    from tests.offload.test_learn_thread import write_locked

    db = tmp_path / "db.sqlite"
    with thread_worker(db) as ep, dealer(ep) as s:
        wide = _final(s, _learn_parts("teach-wide", _views(60.0), place="office")).visit
    hfov = wide["adopted_hfov_deg"]
    with sqlite3.connect(db) as c:
        c.execute("DELETE FROM measured_headings WHERE hfov_deg=?", (hfov,))
    with write_locked(db):
        t0 = time.monotonic()
        locked = Worker(db)
        started_s = time.monotonic() - t0
        served = locked.config.votes.hfov_deg  # at the adopted field of view
        locked.close()
    with sqlite3.connect(db) as c:
        before = c.execute("SELECT count(*) FROM measured_headings WHERE hfov_deg=?", (hfov,))
        left = before.fetchone()[0]
    Worker(db).close()
    with sqlite3.connect(db) as c:
        after = c.execute("SELECT count(*) FROM measured_headings WHERE hfov_deg=?", (hfov,))
        stored = after.fetchone()[0]
    assert (True, hfov, 0, 1) == (started_s < 4.0, served, left, stored), started_s


def test_a_learn_measures_the_cameras_field_of_view(tmp_path: Path) -> None:
    """A learn sweep from a 60 deg camera served by a worker told 48.8: the stored visit
    says the camera measured 60 deg and that it differs; from a 48.8 deg camera it does
    not. The worker also logs the hint to serve with votes.hfov_deg."""
    from tests.offload.conftest import thread_worker

    db = tmp_path / "db.sqlite"
    stored = {}
    with thread_worker(db, camera_auto=False) as ep, dealer(ep) as s:
        for hfov, place in ((60.0, "wide"), (48.8, "usual")):
            parts = _learn_parts(f"teach-{place}", _views(hfov), place=place)
            stored[place] = _final(s, parts).visit
    wide, usual = stored["wide"], stored["usual"]
    assert abs(wide["camera_hfov_deg"] - 60.0) < 0.5 and wide["camera_differs"]
    assert abs(usual["camera_hfov_deg"] - 48.8) < 0.5 and not usual["camera_differs"]
    assert 48.8 == wide["assumed_hfov_deg"]


def test_a_learn_says_what_its_sweep_was_told_before_it_was_stored(
    tmp_path: Path, db_copy: Path
) -> None:
    """Against the places taught before it, a learn sweep of a place taught again is told
    that place; the same sweep taught as a new place is told the old one: a look-alike,
    which robotctl names with the area command. The first learn of a database has no
    places to be told."""
    from tests.offload.conftest import render, thread_worker

    kitchen_b = render("kitchen_B", list(range(0, 360, 10)))
    with thread_worker(db_copy) as ep, dealer(ep) as s:
        again = _final(s, _learn_parts("again", kitchen_b, place="kitchen", visit="B")).visit
        twin = _final(s, _learn_parts("twin", kitchen_b, place="pantry")).visit
    assert "kitchen" == again["told_before"]["confident"] and again["lookalike"] is None
    assert again["told_before"]["frame"] <= 8
    assert "kitchen" == twin["lookalike"] == twin["told_before"]["confident"]

    printed = _printed
    assert "before it was stored, this sweep was told kitchen after" in printed("kitchen", again)
    out = printed("pantry", twin)
    assert "look-alike: against the places taught before, this sweep was told kitchen" in out
    # runnable as printed, given the worker's database (--db is required)
    assert "`offload db area --db DB pantry kitchen --area NAME` on the worker's database" in out
    # a look-alike in an area already: this place joins it (naming the look-alike with
    # another area would take it out of its own)
    assert twin["lookalike_area"] is None  # none declared in this database
    joined = printed("pantry", {**twin, "lookalike_area": "ground floor"})
    want = '`offload db area --db DB pantry --area "ground floor"` (kitchen is in ground floor'
    assert want in joined, joined
    # this place taught again, in an area already, its look-alike in none: the look-alike
    # joins this place's area (naming both with a new one took this place out of its own)
    assert twin["place_area"] is None
    joins = printed("pantry", {**twin, "place_area": "ground floor"})
    want = '`offload db area --db DB kitchen --area "ground floor"` (pantry is in ground floor'
    assert want in joins, joins
    with thread_worker(tmp_path / "new.sqlite") as ep, dealer(ep) as s:
        first = _final(s, _learn_parts("first", kitchen_b, place="kitchen")).visit
    assert "told_before" not in first and "lookalike" not in first
    assert "told" not in printed("kitchen", first)


def _printed(place: str, stored: dict[str, Any]) -> str:
    """What robotctl prints of a learn of `place` whose worker's reply is `stored`."""
    from rich.console import Console

    from robotd.progress import _report

    console = Console(record=True, width=300)
    result = {"place": place, "visit": stored.get("visit"), "frames": 36, "stored": stored}
    _report(console, {"id": 1, "state": "succeeded", "kind": "learn", "result": result}, {})
    return console.export_text()


def test_a_place_taught_again_told_another_asks_whether_the_robot_is_there(
    db_copy: Path,
) -> None:
    """office taught again (it holds office/A) from a sweep of the kitchen is told kitchen
    with confidence: the likelier cause is a robot not in the office, so the learn asks
    that first, with the command that takes this visit out, and only then the area."""
    from tests.offload.conftest import render, thread_worker

    kitchen_b = render("kitchen_B", list(range(0, 360, 10)))
    with thread_worker(db_copy) as ep, dealer(ep) as s:
        parts = _learn_parts("wrong-room", kitchen_b, place="office", visit="B")
        stored = _final(s, parts).visit
    assert ("kitchen", 1, 2) == (
        stored["lookalike"],
        stored["place_visits"],
        stored["places_before"],
    )
    said = " ".join(_printed("office", stored).split())  # whole, however it wrapped
    asked = said.index("is the robot in office? the sweep looked like kitchen: ")
    remove = said.index("`offload db remove office/B --db DB` on the worker's database DB")
    area = said.index("`offload db area --db DB office kitchen --area NAME`")
    assert (True, False) == (asked < remove < area, "look-alike:" in said), said


def test_a_learn_against_one_place_says_nothing_can_be_told_against_it(
    tmp_path: Path, learn_frames: dict[str, Any]
) -> None:
    """Against kitchen alone there is no runner-up (the ratio is 0 whenever it scores), so
    nothing is told with confidence (vision.decide): neither the hallway's sweep nor the
    kitchen seen from another spot, taught as a new place, both of which were told kitchen
    before; the learn says why by name, where it said only 'no place ... (best kitchen)'."""
    import shutil

    from tests.offload.conftest import render, thread_worker
    from vision.config import preset
    from vision.database import KeypointDB

    one = tmp_path / "one.sqlite"
    with KeypointDB(one) as db:
        db.add_visit("kitchen", "A", learn_frames["kitchen"], config=preset("default"))
    other, alone = tmp_path / "other.sqlite", tmp_path / "alone.sqlite"
    shutil.copy(one, other)
    shutil.copy(one, alone)  # the learns below store their visits: kitchen stays alone here
    sweep = [10.0 * i for i in range(36)]
    with thread_worker(one) as ep, dealer(ep) as s:
        hall = _final(s, _learn_parts("hall", render("hallway_A", sweep), place="hallway")).visit
    with thread_worker(other) as ep, dealer(ep) as s:
        twin = _final(s, _learn_parts("twin", render("kitchen_B", sweep), place="pantry")).visit
    for visit, place in ((hall, "hallway"), (twin, "pantry")):
        t = visit["told_before"]
        assert (1, "kitchen", 0.0, None, None) == (
            visit["places_before"], t["answer"], t["ratio"], t["confident"], visit["lookalike"]
        )  # fmt: skip
        said = " ".join(_printed(place, visit).split())
        want = (
            "against kitchen alone, the only place taught before, no sweep is told anything"
            " with confidence (one place has no runner-up to compare it with)"
        )
        assert want in said, said
    # a localise there turns the whole sweep, kitchen its best guess; robotctl says why
    kitchen_b = render("kitchen_B", sweep)
    with thread_worker(alone) as ep, dealer(ep) as s:
        d = _final(s, _sweep_parts("where", kitchen_b, "localise")).decision
    assert ("unknown", "kitchen", 36) == (d.status, d.best_place, d.frame_count)
    said = " ".join(_localised(d.model_dump()).split())
    assert "only one place is taught (kitchen)" in said, said


def _localised(decision: dict[str, Any]) -> str:
    """What robotctl prints of a localise whose worker's final decision is `decision`."""
    from rich.console import Console

    from robotd.progress import _report

    console = Console(record=True, width=300)
    result = {"decision": decision, "frames": 36, "frames_planned": 36}
    _report(console, {"id": 1, "state": "succeeded", "kind": "localise", "result": result}, {})
    return console.export_text()


def test_a_serving_worker_forgets_a_place_removed_behind_it(db_copy: Path, query_frames) -> None:
    """`offload db remove` while a worker serves: once its learn thread has loaded the
    database again (the sweep that noticed the change is answered from the database as it
    was), its sweeps score only what is left."""
    from offload.cli import main as offload
    from tests.offload.conftest import thread_worker

    with thread_worker(db_copy) as ep, dealer(ep) as s:
        before = _final(s, _sweep_parts("before", query_frames, "localise")).decision
        assert 0 == offload(["db", "remove", "office", "--db", str(db_copy)])
        deadline, n = time.monotonic() + 30, 0
        while True:
            n += 1
            after = _final(s, _sweep_parts(f"after{n}", query_frames, "localise")).decision
            if "office" not in after.scores or time.monotonic() > deadline:
                break
    assert {"kitchen", "office"} == set(before.scores)
    assert ["kitchen"] == list(after.scores) and "kitchen" == after.best_place
