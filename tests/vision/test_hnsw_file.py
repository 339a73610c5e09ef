"""The search graph kept in a file beside the database (vision.hnsw_file): read back where
it fits the database, extended by visits learned since, built again where it does not."""

import os

import numpy as np
import pytest

from hal.world.equirect import render_view
from vision.config import preset
from vision.hnsw import row_index
from vision.hnsw_file import graph_path, load, next_start
from vision.session import Localiser, load_model

from .conftest import graph_holds_the_descriptors, make_pano, sweep_frames, visit_of

CFG = preset("default")


@pytest.fixture
def db(two_rooms):
    return two_rooms


def _neighbours(loc: Localiser, queries: np.ndarray) -> np.ndarray:
    """The model rows the graph returns for `queries`, nearest first."""
    built = row_index(loc.model, CFG.votes)
    _, ids = built.index.search(queries, 32)
    return built.rows[ids]


def test_a_start_reads_the_graph_the_last_start_built_and_finds_the_same_neighbours(db):
    """The first start builds the graph and writes it beside the database; the next reads
    it (not built) and returns, for every query, the same 32 rows in the same order."""
    path = graph_path(db.path)
    first = Localiser(db, CFG, path)
    assert ("built", True, None) == (first.graph.source, first.graph.saved, first.graph.error)
    assert path.exists() and path.stat().st_size < first.model.desc.nbytes  # links, no vectors
    second = Localiser(db, CFG, path)
    assert ("loaded", True) == (second.graph.source, second.graph.saved)
    assert graph_holds_the_descriptors(first.model) and graph_holds_the_descriptors(second.model)
    assert np.array_equal(first.model.desc, second.model.desc)
    queries = first.model.desc[::5] + np.float32(0.01)
    assert np.array_equal(_neighbours(first, queries), _neighbours(second, queries))


def test_a_start_reading_the_file_gives_the_graph_the_models_descriptors_where_they_lie(db):
    """The file holds links, not vectors: a start that reads it in the model's row order
    gives the read graph the memory the model made its descriptors in (no copy), and its
    neighbours are those of the graph built from them."""
    path = graph_path(db.path)
    built = Localiser(db, CFG, path)
    model = load_model(db, CFG)
    at = model.desc.__array_interface__["data"][0]
    assert load(path, model, CFG.votes) == "loaded"
    assert model.desc.__array_interface__["data"][0] == at
    assert graph_holds_the_descriptors(model)
    queries = built.model.desc[::5] + np.float32(0.01)
    _, ids = row_index(model, CFG.votes).index.search(queries, 32)
    assert np.array_equal(_neighbours(built, queries), ids)


def test_a_visit_learned_since_is_added_to_the_read_graph(db, panos):
    """room1 learned after the file was written: its rows fall between room0's and room2's,
    the read graph gets them added (extended, not built), every row is found where it now
    is, the file is written again, and a sweep in room1 names it."""
    path = graph_path(db.path)
    Localiser(db, CFG, path)
    db.add_visit("room1", "A", sweep_frames(panos["room1"]), CFG)
    loc = Localiser(db, CFG, path)
    assert ("extended", True) == (loc.graph.source, loc.graph.saved)
    m = loc.model
    # one copy of the descriptors, the graph's, the rows a model without a graph holds
    assert graph_holds_the_descriptors(m)
    assert np.array_equal(m.desc, Localiser(db, preset("default+votes.search=exact")).model.desc)
    sample = np.arange(0, m.desc.shape[0], 7)
    found = _neighbours(loc, m.desc[sample])[:, 0]
    # HNSW is approximate: a row is found, or another row with the same descriptor
    assert np.all(m.desc[found] == m.desc[sample], axis=1).mean() > 0.99
    assert "loaded" == Localiser(db, CFG, path).graph.source
    sweep = loc.start()
    seen = visit_of(panos["room1"], 0.0, seed=7)
    for i in range(6):
        sweep.add_frame(render_view(seen, 10.0 * i, 320, 240), 10.0 * i)
    assert "room1" == sweep.finish().best_place


@pytest.mark.parametrize("change", ["replaced", "removed"])
def test_a_visit_replaced_or_removed_since_gets_a_graph_built_anew(db, change):
    """A graph cannot lose rows, and a visit whose descriptors changed cannot keep its
    links: the file does not fit, the graph is built of the model's own rows (in order),
    and written in its place."""
    path = graph_path(db.path)
    Localiser(db, CFG, path)
    if change == "replaced":
        db.add_visit("room0", "A", sweep_frames(make_pano(999)), CFG, replace=True)
    else:
        db.remove(["room2/A"])
    loc = Localiser(db, CFG, path)
    assert "rebuilt" == loc.graph.source
    assert np.array_equal(np.arange(loc.model.desc.shape[0]), row_index(loc.model, CFG.votes).rows)
    assert "loaded" == Localiser(db, CFG, path).graph.source


def _a_link_changed(whole: bytes, rows: int) -> bytes:
    """`whole` with one link of its graph pointing to another row: the low byte of an int32
    in the second half of the file whose neighbours are links too (in range) flipped."""
    for shift in range(4):  # where the int32s begin is not known here
        ids = np.frombuffer(whole[shift:][: (len(whole) - shift) // 4 * 4], "<i4")
        half = ids.size // 2
        ok = (ids[half:] >= 0) & (ids[half:] < rows - 1)
        run = ok[:-2] & ok[1:-1] & ok[2:]
        if run.any():
            at = shift + 4 * (half + 1 + int(np.argmax(run)))
            return whole[:at] + bytes([whole[at] ^ 1]) + whole[at + 1 :]
    raise AssertionError("no link found in the file")


@pytest.mark.parametrize(
    "damage", ["empty", "garbage", "cut_in_header", "cut_in_graph", "a_link_changed"]
)
def test_a_damaged_file_is_built_again_never_an_error(db, damage):
    """A file cut short (a disk filled while it was written by another program),
    overwritten, or with one link of its graph changed does not stop a start: the graph is
    built and the file written whole. (faiss itself refuses a link out of range; a link to
    another row only the file's sum tells.)"""
    path = graph_path(db.path)
    loc = Localiser(db, CFG, path)
    whole = path.read_bytes()
    cut = {
        "empty": b"",
        "garbage": bytes(range(256)) * 64,
        "cut_in_header": whole[:40],
        "cut_in_graph": whole[: len(whole) - 1000],
        "a_link_changed": _a_link_changed(whole, loc.model.desc.shape[0]),
    }[damage]
    path.write_bytes(cut)
    loc = Localiser(db, CFG, path)
    assert ("rebuilt", True) == (loc.graph.source, loc.graph.saved)
    assert path.read_bytes() != cut and "loaded" == Localiser(db, CFG, path).graph.source


def test_another_graph_degree_does_not_read_the_file(db):
    """The file was built with 16 links a node; a worker configured for 24 builds its own."""
    path = graph_path(db.path)
    Localiser(db, CFG, path)
    cfg = preset("default+votes.hnsw_m=24")
    loc = Localiser(db, cfg, path)
    assert "rebuilt" == loc.graph.source
    assert 24 == row_index(loc.model, cfg.votes).index.hnsw.nb_neighbors(1)


def test_a_file_that_cannot_be_written_is_reported_and_the_graph_serves(db, tmp_path):
    """A folder the file cannot be written in (here: not there) is said, not raised: the
    graph is built and searched as before."""
    path = tmp_path / "no-such-folder" / "k.sqlite-hnsw"
    loc = Localiser(db, CFG, path)
    assert ("built", False) == (loc.graph.source, loc.graph.saved)
    assert str(path) in loc.graph.error
    rows = np.arange(0, loc.model.desc.shape[0], 11)
    assert np.array_equal(rows, _neighbours(loc, loc.model.desc[rows])[:, 0])


def test_the_file_is_made_as_any_file_is_not_private_to_its_maker(db):
    """Its mode is the umask's (0644 under 022), as the database's: a worker of another
    user reading the same database reads the graph too (a temporary file's 0600 would
    keep it out, building the graph at every start)."""
    old = os.umask(0o022)
    try:
        Localiser(db, CFG, graph_path(db.path))
    finally:
        os.umask(old)
    assert 0o644 == graph_path(db.path).stat().st_mode & 0o777
    assert [graph_path(db.path).name] == [p.name for p in db.path.parent.glob("*-hnsw*")]


def test_without_a_file_nothing_is_written(db, tmp_path):
    """Localiser's default (bench, tests, library callers): the graph is built in memory."""
    loc = Localiser(db, CFG)
    assert loc.graph is None and not graph_path(db.path).exists()


@pytest.mark.parametrize(
    ("change", "spec"),
    [
        ("none", "default"),
        ("learned", "default"),
        ("removed", "default"),
        ("replaced", "default"),
        ("none", "default+votes.hnsw_m=24"),
        ("no_file", "default"),
        ("cut_in_header", "default"),
        ("none", "default+votes.search=exact"),
    ],
)
def test_stats_foresees_from_the_header_what_the_next_start_does(db, panos, change, spec):
    """`next_start` (what `offload db stats` says) from the file's header and the
    database's keypoint counts alone is what a start then does with the file."""
    path = graph_path(db.path)
    Localiser(db, CFG, path)
    if change == "learned":
        db.add_visit("room1", "A", sweep_frames(panos["room1"]), CFG)
    elif change == "removed":
        db.remove(["room2/A"])
    elif change == "replaced":
        db.add_visit("room0", "A", sweep_frames(make_pano(999)), CFG, replace=True)
    elif change == "no_file":
        path.unlink()
    elif change == "cut_in_header":
        path.write_bytes(path.read_bytes()[:40])
    cfg = preset(spec)
    said = next_start(path, db.visit_keypoints(cfg.score.use_pruned), cfg.votes)
    graph = Localiser(db, cfg, path).graph
    assert said.next_start == ("unused" if graph is None else graph.source), said.why
