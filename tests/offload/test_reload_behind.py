"""A serving worker answers from the database as another process left it: a visit replaced
(`offload db import --replace`, a real process) is in its sweeps once the learn thread has
loaded it again (the loop answering from the model in use meanwhile), and the graph that
reload rebuilt is written back to the graph file for the next start."""

from __future__ import annotations

import sqlite3
import time
from pathlib import Path
from typing import Any

import pytest

from offload.client import OffloadClient
from offload.codec import decode as decode_msg
from offload.codec import pack
from offload.protocol import End
from offload.worker import Worker
from tests.offload.conftest import (
    H,
    W,
    frame_parts,
    render,
    run_offload,
    thread_worker,
)
from vision.config import preset
from vision.database import KeypointDB
from vision.extract import decode
from vision.hnsw_file import graph_path, next_start
from vision.session import Localiser


@pytest.fixture(scope="module")
def office_as_kitchen(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A dataset whose kitchen/A is the office (36 views)."""
    root = tmp_path_factory.mktemp("replace-ds")
    folder = root / "kitchen" / "A"
    folder.mkdir(parents=True)
    for h, jpeg in render("office_A", list(range(0, 360, 10))):
        (folder / f"{int(h):03d}.jpg").write_bytes(jpeg)
    return root


def _final(c: OffloadClient, sid: str, frames: list) -> dict[str, Any]:
    c.start_sweep(sid, "localise")
    for seq, (h, jpeg) in enumerate(frames):
        c.send_frame(sid, seq, h, (0.0, 0.0, h), jpeg, W, H)
    return c.end_sweep(sid, 30).decision.model_dump()


def _fresh(db: Path, frames: list) -> dict[str, Any]:
    """The final decision a worker started now on `db` gives."""
    with KeypointDB(db) as kdb:
        sweep = Localiser(kdb, preset("default")).start()
        for h, jpeg in frames:
            sweep.add_frame(decode(jpeg), h)
        return sweep.finish().model_dump()


def _scores(d: dict[str, Any]) -> dict[str, float]:
    return {p: round(s, 6) for p, s in d["scores"].items()}


def test_a_visit_replaced_by_another_process_is_in_the_sweeps_after_its_reload(
    db_copy: Path, tmp_path: Path, query_frames: list, office_as_kitchen: Path
) -> None:
    """`offload db import --replace` while the worker serves: within seconds its sweeps
    score as a worker started on the replaced database does."""
    frames = query_frames[:4]
    with (
        thread_worker(db_copy, graph_file=graph_path(db_copy)) as ep,
        OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=20) as c,
    ):
        before = _final(c, "s1", frames)
        run = run_offload("db", "import", office_as_kitchen, "--db", db_copy, "--replace")
        assert 0 == run.returncode, run.stderr
        fresh = _fresh(db_copy, frames)
        deadline = time.monotonic() + 30
        after = _final(c, "s2", frames)  # opens the reload; may be answered before it is in
        n = 3
        while _scores(after) != _scores(fresh) and time.monotonic() < deadline:
            time.sleep(0.2)
            after = _final(c, f"s{n}", frames)
            n += 1
    assert _scores(before) != _scores(fresh)  # the replace changes the answer
    assert _scores(fresh) == _scores(after)


def _other_commit(db: Path) -> None:
    """Another connection's commit: a visit's kept keypoints rewritten (the bytes reversed)."""
    conn = sqlite3.connect(db)
    with conn:
        set_id, keep = conn.execute("SELECT id, keep FROM sets ORDER BY id").fetchone()
        conn.execute("UPDATE sets SET keep=? WHERE id=?", (bytes(keep)[::-1], set_id))
    conn.close()


def _wait_idle(w: Worker, timeout_s: float = 60.0) -> None:
    """Collect the learn thread's outcomes until it holds no job."""
    deadline = time.monotonic() + timeout_s
    while w.learning and time.monotonic() < deadline:
        assert [] == w.finished()  # a reload answers no one
        time.sleep(0.02)
    assert not w.learning


def test_a_reload_runs_on_the_learn_thread_the_loop_answering_meanwhile(
    db_copy: Path, query_frames: list
) -> None:
    """A sweep opened after another process's commit is answered at once from the model in
    use; the learn thread loads the database, the loop swaps it in when it collects the
    outcome, and the sweep after that loads nothing again."""
    w = Worker(db_copy)
    try:
        w.start_learner()
        _open_localise(w, "s1", query_frames[0])
        first = w.localiser
        _other_commit(db_copy)
        _open_localise(w, "s2", query_frames[0])  # answered; the load handed over
        assert first is w.localiser and w.learning
        _open_localise(w, "s3", query_frames[0])  # no second reload while one is under way
        assert first is w.localiser
        _wait_idle(w)
        reloaded = w.localiser
        assert first is not reloaded
        assert reloaded.db is w.db  # the loop's own connection, as at the start
        _open_localise(w, "s4", query_frames[0])
        assert reloaded is w.localiser and not w.learning
    finally:
        w.close()


def test_a_commit_during_a_reload_is_loaded_by_the_next(db_copy: Path, query_frames: list) -> None:
    """A commit made while the learn thread loads is not lost: the stamp the reload moves
    to was read before it was handed over, so the next sweep loads again."""
    w = Worker(db_copy)
    try:
        w.start_learner()
        _other_commit(db_copy)
        _open_localise(w, "s1", query_frames[0])
        _other_commit(db_copy)  # may land before or after the thread's read: either way
        _wait_idle(w)
        second = w.localiser
        _open_localise(w, "s2", query_frames[0])
        assert w.learning
        _wait_idle(w)
        assert second is not w.localiser
    finally:
        w.close()


def test_the_graph_a_reload_rebuilt_is_written_to_the_graph_file(
    db_copy: Path, tmp_path: Path, query_frames: list, office_as_kitchen: Path
) -> None:
    """After that reload the graph file holds the database's visits as they are now: the
    next start reads it (`loaded`) instead of building it."""
    gfile = graph_path(db_copy)
    with (
        thread_worker(db_copy, graph_file=gfile) as ep,
        OffloadClient([ep], tmp_path / "spool", insecure=True, timeout_s=20) as c,
    ):
        _final(c, "s1", query_frames[:2])
        run = run_offload("db", "import", office_as_kitchen, "--db", db_copy, "--replace")
        assert 0 == run.returncode, run.stderr
        _final(c, "s2", query_frames[:2])
    with KeypointDB(db_copy) as kdb:
        rows = kdb.visit_keypoints(preset("default").score.use_pruned)
    assert "loaded" == next_start(gfile, rows, preset("default").votes).next_start
    with KeypointDB(db_copy) as kdb:
        localiser = Localiser(kdb, preset("default"), gfile)
    assert localiser.graph is not None
    assert "loaded" == localiser.graph.source


def _open_localise(w: Worker, sweep: str, shot: tuple[float, bytes]) -> None:
    """Seq 0 of a localise sweep, handed to the worker: where it checks the database."""
    reply = w.handle(frame_parts(sweep, 0, shot))
    assert reply is not None and "error" != decode_msg([reply])[0].kind


def test_a_commit_that_changes_no_count_is_noticed(db_copy: Path, query_frames: list) -> None:
    """Another connection's commit the catalogue's counts cannot see (a visit's kept
    keypoints rewritten as they were: a prune or re-extraction to the same counts) is
    reloaded at the next sweep."""
    w = Worker(db_copy)  # no learn thread: loaded on the spot
    try:
        _open_localise(w, "s1", query_frames[0])
        first = w.localiser
        _other_commit(db_copy)  # other keypoints kept, as many
        _open_localise(w, "s2", query_frames[0])
        assert first is not w.localiser
    finally:
        w.close()


def test_a_sweep_with_nothing_changed_loads_nothing(db_copy: Path, query_frames: list) -> None:
    """Sweeps on a database no one wrote keep the model the worker started with."""
    w = Worker(db_copy)
    try:
        first = w.localiser
        for i in range(3):
            _open_localise(w, f"s{i}", query_frames[0])
        assert first is w.localiser
    finally:
        w.close()


def test_a_learn_here_is_not_loaded_again_by_the_next_sweep(
    db_copy: Path, query_frames: list, learn_frames: dict
) -> None:
    """The learn thread's commit changes the loop connection's data_version, but the
    load the learn made is the database as it stands: the next sweep keeps it."""
    w = Worker(db_copy)
    try:
        w.start_learner()
        for seq, shot in enumerate(learn_frames["office"]):
            assert w.handle(frame_parts("L", seq, shot, "learn", place="hall", visit="A"))
        assert w.handle([pack(End(sweep_id="L", frame_count=36))], route="r") is None
        deadline = time.monotonic() + 60
        done: list = []
        while not done and time.monotonic() < deadline:
            done = w.finished()
            time.sleep(0.05)
        assert "final" == decode_msg([done[0][1]])[0].kind
        learned = w.localiser
        _open_localise(w, "Q", query_frames[0])
        assert learned is w.localiser
        assert ("hall", "A") in learned.model.visit_names
    finally:
        w.close()


def test_a_reload_that_changes_no_graph_writes_no_graph_file(
    db_copy: Path, query_frames: list
) -> None:
    """After a reload that rebuilt the graph and wrote it to its file, a commit that leaves
    every row as it was (an area set) reloads without writing the file again (it logged
    the last reload's graph again and rewrote the file at each such commit)."""
    w = Worker(db_copy, graph_file=graph_path(db_copy))
    try:
        w.start_learner()
        _other_commit(db_copy)  # a set's kept keypoints: the graph rebuilt, written
        _open_localise(w, "s1", query_frames[0])
        _wait_idle(w)
        assert w.loads.wait_saved(60) and 1 == w.loads._saves
        with KeypointDB(db_copy) as kdb:
            kdb.set_area("downstairs", [kdb.places()[0]])
        _open_localise(w, "s2", query_frames[0])
        _wait_idle(w)
        assert w.localiser.graph is None and 1 == w.loads._saves
        assert "downstairs" in w.localiser.model.areas.values()
    finally:
        w.close()


def test_a_database_a_newer_offload_upgraded_is_neither_loaded_nor_written(
    db_copy: Path, query_frames: list, learn_frames: dict
) -> None:
    """A newer offload sharing the file upgrades its schema while this worker serves: the
    reload is refused (the model in use answers on) and a learn's end is refused, naming
    both versions, rather than written into a file of a schema this worker does not know."""
    from vision.schema import SCHEMA_VERSION

    w = Worker(db_copy)
    try:
        w.start_learner()
        first = w.localiser
        conn = sqlite3.connect(db_copy)
        conn.execute(f"PRAGMA user_version={SCHEMA_VERSION + 1}")
        conn.close()
        _open_localise(w, "s1", query_frames[0])
        _wait_idle(w)
        assert first is w.localiser  # the reload failed: the model in use kept
        for seq, shot in enumerate(learn_frames["office"][:4]):
            assert w.handle(frame_parts("L", seq, shot, "learn", place="hall", visit="A"))
        assert w.handle([pack(End(sweep_id="L", frame_count=4))], route="r") is None
        deadline, done = time.monotonic() + 60, []
        while not done and time.monotonic() < deadline:
            done = w.finished()
            time.sleep(0.05)
        reply = decode_msg([done[0][1]])[0]
    finally:
        w.close()
    assert ("error", "db_error") == (reply.kind, reply.code)
    assert f"schema version {SCHEMA_VERSION + 1}, newer than this program's" in reply.message
