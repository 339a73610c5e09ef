"""The HNSW graph carried from one model to the next when a visit is learned."""

import gc
import json
import subprocess
import sys
from pathlib import Path

import faiss
import numpy as np
import pytest

from hal.world.equirect import render_view
from vision.bench_corpus import load_corpus
from vision.config import preset
from vision.hnsw import _put_in_row_order, extend, row_index, share
from vision.session import Localiser, build_model, load_model

from .conftest import graph_holds_the_descriptors, make_pano, sweep_frames, visit_of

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
    model, room2's move up; the graph grows by room1's rows (not rebuilt), its ids put in
    the new rows' order, and returns every descriptor at its new row, old and new."""
    loc = Localiser(db, CFG)
    old = loc.model
    before = row_index(old, CFG.votes)
    kept = old.desc.copy()
    db.add_visit("room1", "A", sweep_frames(panos["room1"]), CFG)
    loc.reload()
    after = row_index(loc.model, CFG.votes)
    m = loc.model
    assert after.index is not before.index  # a copy: sweeps begun on the old one go on
    assert np.array_equal(old.desc, kept) and before.index.ntotal == kept.shape[0]
    n1 = int(m.visit_rows[1, 1] - m.visit_rows[1, 0])
    assert after.index.ntotal == m.desc.shape[0] == before.index.ntotal + n1
    assert np.array_equal(np.arange(m.desc.shape[0]), after.rows)
    # extended, not rebuilt: each old node keeps the level it was drawn (a build in the new
    # order would draw room2's nodes' levels after room1's)
    levels = faiss.vector_to_array(before.index.hnsw.levels)
    now = faiss.vector_to_array(after.index.hnsw.levels)
    a0, b0 = m.visit_rows[0]
    assert np.array_equal(now[a0:b0], levels[a0:b0])
    assert np.array_equal(now[m.visit_rows[2, 0] : m.visit_rows[2, 1]], levels[b0:])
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


def test_a_learned_visits_graph_is_the_one_faiss_would_copy_grow_and_renumber(db, panos):
    """A learn copies the graph and puts the new visit's rows in place by moving the later
    rows up a chunk at a time (vision/hnsw.py): the graph is byte for byte the one faiss's
    own copy, add and renumbering give. Any other order (an older graph file) faiss
    renumbers."""
    loc = Localiser(db, CFG)
    ref = faiss.clone_index(row_index(loc.model, CFG.votes).index)
    db.add_visit("room1", "A", sweep_frames(panos["room1"]), CFG)
    loc.reload()
    m = loc.model
    (a, b), n = m.visit_rows[1], m.desc.shape[0]
    ref.add(m.desc[a:b])
    order = np.concatenate([np.arange(a), np.arange(n - (b - a), n), np.arange(a, n - (b - a))])
    ref.permute_entries(order)
    got = row_index(m, CFG.votes).index
    assert np.array_equal(faiss.serialize_index(ref), faiss.serialize_index(got))
    rows = np.random.default_rng(3).permutation(n)
    order = np.empty(n, np.int64)
    order[rows] = np.arange(n)
    mine = faiss.clone_index(got)
    _put_in_row_order(mine, rows)
    got.permute_entries(order)
    assert np.array_equal(faiss.serialize_index(got), faiss.serialize_index(mine))


def _address(a: np.ndarray) -> int:
    return int(a.__array_interface__["data"][0])


def _graph_bytes(model) -> np.ndarray:
    return faiss.serialize_index(row_index(model, CFG.votes).index)


def test_a_graph_is_made_of_its_models_descriptors_where_they_lie_at_a_start_and_a_learn(db, panos):
    """A model searched by a graph makes its descriptors in memory its graph takes over:
    the graph holds them where the model made them, not in a copy (a start's peak at
    685,616 rows 976 -> 653 MB, a learn's 1,473 -> 1,162), and it is byte for byte the graph
    faiss builds, or extends, from a copy. A learned visit between two others (room1) is
    moved to the end of that memory for the graph's add and back into its rows' place."""
    old = load_model(db, CFG)
    at, plain = _address(old.desc), np.array(old.desc)
    early = old.desc[5:9]  # a view from before the graph: it holds the graph after
    ref = faiss.IndexHNSWFlat(plain.shape[1], CFG.votes.hnsw_m, faiss.METRIC_INNER_PRODUCT)
    ref.hnsw.efConstruction = 2 * CFG.votes.hnsw_m
    ref.add(plain)
    ref.hnsw.efSearch = CFG.votes.ef_search  # as row_index sets it
    assert np.array_equal(_graph_bytes(old), faiss.serialize_index(ref))
    assert _address(old.desc) == at and np.array_equal(old.desc, plain)

    db.add_visit("room1", "A", sweep_frames(panos["room1"]), CFG)
    new, copied = load_model(db, CFG), load_model(db, CFG)
    at, copied.desc = _address(new.desc), np.array(copied.desc)  # a copy: faiss's own path
    assert extend(old, new, CFG.votes) and extend(old, copied, CFG.votes)
    assert _address(new.desc) == at
    assert np.array_equal(_graph_bytes(new), _graph_bytes(copied))
    exact = load_model(db, preset("default+votes.search=exact"))
    assert np.array_equal(new.desc, exact.desc) and np.array_equal(copied.desc, exact.desc)
    del old, new, copied
    gc.collect()
    assert np.array_equal(early, plain[5:9])  # its memory not freed with the models


def test_the_graph_holds_the_models_descriptors_built_or_extended(db, panos):
    """A worker keeps one copy of its descriptors: the graph's. They are the rows a model
    without a graph holds, built or after a learn, and a view of them taken from a model
    stays whole after the model and its graph are dropped."""
    loc = Localiser(db, CFG)
    plain = Localiser(db, preset("default+votes.search=exact")).model
    assert graph_holds_the_descriptors(loc.model)
    assert np.array_equal(loc.model.desc, plain.desc)
    db.add_visit("room1", "A", sweep_frames(panos["room1"]), CFG)
    loc.reload()
    plain = Localiser(db, preset("default+votes.search=exact")).model
    assert graph_holds_the_descriptors(loc.model)
    assert np.array_equal(loc.model.desc, plain.desc)
    part = loc.model.desc[100:110]
    del loc
    gc.collect()
    assert np.array_equal(part, plain.desc[100:110])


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


@pytest.fixture(scope="module")
def corpus(dataset):
    """The tests' dataset extracted with CFG once for the module (216 frames), only read."""
    return load_corpus(dataset, CFG)


def test_the_learn_benchmark_extends_and_finds_what_exact_search_finds(corpus):
    """bench.learn_index on the tests' dataset twice over: the graph is extended, and it
    returns nearly all of the 32 exact nearest rows, as a graph built anew does."""
    from bench.learn_index import measure

    base = [r for k in corpus.records for r in corpus.records[k]]
    row = measure(base, 2, CFG)
    assert (True, 12) == (row["extended"], row["visits"])
    assert row["recall_extended"] > 0.9 and row["recall_built"] > 0.9


@pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="needs Linux's /proc")
def test_the_learn_benchmark_measures_a_workers_memory_in_a_process_of_its_own(dataset, corpus):
    """`--memory-of` prints one JSON line: the rows of the database it was told, and the
    memory of its model and graph, which holds the descriptors once (not twice). Ten copies
    (150,090 rows) make the descriptors most of it, as forty did, in a quarter of the time."""
    cmd = [sys.executable, "-m", "bench.learn_index", str(dataset), "--memory-of", "10"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    got = json.loads(done.stdout.splitlines()[-1])
    rows = sum(int(r.keep.sum()) for k in corpus.records for r in corpus.records[k])
    assert got["rows"] == 10 * rows
    assert 0 < got["descriptors_mb"] <= got["start_mb"] <= got["start_peak_mb"]
    assert got["start_mb"] < 2 * got["descriptors_mb"]
    assert got["learned_mb"] <= got["learn_peak_mb"]
