"""The HNSW graph carried from one model to the next when a visit is learned."""

import numpy as np
import pytest

from hal.world.equirect import render_view
from vision.config import preset
from vision.hnsw import extend, row_index, share
from vision.session import Localiser, build_model

from .conftest import make_pano, sweep_frames, visit_of

CFG = preset("default")


@pytest.fixture
def db(two_rooms):
    return two_rooms


def _found(model, rows: np.ndarray) -> np.ndarray:
    """The model row the graph returns first for each of `rows`' own descriptors."""
    built = row_index(model, CFG.votes)
    _, ids = built.index.search(model.desc[rows], 1)
    return built.rows[ids[:, 0]]


def test_a_learned_visit_extends_the_graph_and_every_row_is_found_where_it_now_is(db, panos):
    """room1 is learned between room0 and room2: its rows fall between theirs in the new
    model, room2's move up; the graph grows by room1's rows (not rebuilt) and returns every
    descriptor at its new row, old and new."""
    loc = Localiser(db, CFG)
    before = row_index(loc.model, CFG.votes)
    db.add_visit("room1", "A", sweep_frames(panos["room1"]), CFG)
    loc.reload()
    after = row_index(loc.model, CFG.votes)
    m = loc.model
    assert after.index is not before.index  # a copy: sweeps begun on the old one go on
    assert (
        after.index.ntotal
        == m.desc.shape[0]
        == before.index.ntotal + int(m.visit_rows[1, 1] - m.visit_rows[1, 0])
    )
    # extended, not rebuilt: the old graph ids first, room2's now after room1's rows
    assert np.array_equal(np.arange(*m.visit_rows[1]), after.rows[before.index.ntotal :])
    assert np.array_equal(
        np.arange(*m.visit_rows[2]),
        after.rows[m.visit_rows[0, 1] :][: int(m.visit_rows[2, 1] - m.visit_rows[2, 0])],
    )
    sample = np.arange(0, m.desc.shape[0], 7)
    found = _found(m, sample)
    # HNSW is approximate: a row is found, or another row with the same descriptor
    same = np.all(m.desc[found] == m.desc[sample], axis=1)
    assert same.mean() > 0.99
    # and a sweep in the learned room names it
    sweep = loc.start()
    seen = visit_of(panos["room1"], 0.0, seed=7)
    for i in range(6):
        sweep.add_frame(render_view(seen, 10.0 * i, 320, 240), 10.0 * i)
    assert "room1" == sweep.finish().best_place


def test_a_visit_changed_behind_the_workers_back_gets_a_graph_of_its_own(db, panos):
    """A visit replaced in the file (another process imported it anew) cannot be carried:
    the next model builds its graph from scratch, of its own rows."""
    loc = Localiser(db, CFG)
    before = row_index(loc.model, CFG.votes)
    db.add_visit("room0", "A", sweep_frames(make_pano(999)), CFG, replace=True)
    loc.reload()
    after = row_index(loc.model, CFG.votes)
    assert after.index is not before.index
    assert np.array_equal(np.arange(loc.model.desc.shape[0]), after.rows)


def test_a_model_less_a_visit_searches_the_whole_graph_without_its_rows(db, panos):
    """`share` (one graph for a check that leaves each visit out in turn): the model
    without room0 searches the graph of all three rooms, gets back rows of its own only,
    at their place in it, and as near as exact search gets them; the left-out room's own
    descriptors, which the graph holds, are never returned."""
    db.add_visit("room1", "A", sweep_frames(panos["room1"]), CFG)
    records = db.sets()
    full = build_model(records, CFG)
    rest = build_model([r for r in records if r.place != "room0"], CFG)
    share(full, rest, CFG.votes)
    shared = row_index(rest, CFG.votes)
    assert shared.index is row_index(full, CFG.votes).index  # one graph, not a new one
    gone = full.desc[slice(*full.visit_rows[0])]
    for q in (gone, rest.desc[::5]):
        _, ids = shared.search(q, CFG.votes.neighbours, CFG.votes.ef_search)
        rows = shared.rows[ids[ids >= 0]]
        assert rows.size and (rows >= 0).all() and (rows < rest.desc.shape[0]).all()
        exact = np.argmax(q @ rest.desc.T, axis=1)
        got = shared.rows[ids[:, 0]]
        assert np.mean(np.all(rest.desc[got] == rest.desc[exact], axis=1)) > 0.97
    # a learn never grows a graph that is another model's
    assert not extend(rest, build_model(records, CFG), CFG.votes)


def test_a_graph_is_shared_only_with_a_model_of_the_same_rows(db, panos):
    """A model holding a visit the graph's model does not (or that visit with other rows)
    is refused, by the visit's name: its rows would be found at others' places."""
    records = db.sets()
    full = build_model([r for r in records if r.place != "room2"], CFG)
    with pytest.raises(ValueError, match=r"room2.*not in the model"):
        share(full, build_model(records, CFG), CFG.votes)
    db.add_visit("room0", "A", sweep_frames(make_pano(999)), CFG, replace=True)
    with pytest.raises(ValueError, match=r"room0.*other rows"):
        share(full, build_model(db.sets(), CFG), CFG.votes)


def test_the_learn_benchmark_extends_and_finds_what_exact_search_finds(dataset):
    """bench.learn_index on the tests' dataset twice over: the graph is extended, and it
    returns nearly all of the 32 exact nearest rows, as a graph built anew does."""
    from bench.learn_index import measure
    from vision.bench_corpus import load_corpus

    corpus = load_corpus(dataset, CFG)
    base = [r for k in corpus.records for r in corpus.records[k]]
    row = measure(base, 2, CFG)
    assert (True, 12) == (row["extended"], row["visits"])
    assert row["recall_extended"] > 0.9 and row["recall_built"] > 0.9
