"""offload db lookalikes: every stored visit localised against the others."""

import json
import shutil

import pytest

from offload.cli import main as offload
from robotd.errors import DatabaseError
from vision.bench import run_protocol
from vision.bench_corpus import load_corpus
from vision.config import preset
from vision.database import KeypointDB
from vision.lookalikes import check_visits, lookalikes

from .conftest import make_pano, sweep_frames, visit_of


@pytest.fixture(scope="module")
def imported(tmp_path_factory, dataset):
    path = tmp_path_factory.mktemp("lookalikes") / "k.sqlite"
    assert 0 == offload(["db", "import", str(dataset), "--db", str(path)])
    return path


def test_a_visit_is_told_what_the_benchmark_tells_it(imported, dataset):
    """With its place's other visits a visit is the benchmark's leave-one-visit-out query,
    with its place left out its leave-one-place-out query, frame for frame (here: the
    check's one shared search graph finds near, not always the same, neighbours as the
    benchmark's graph per query, docs/offload.md)."""
    config = preset("default")
    with KeypointDB(imported, create=False) as db:
        checks = check_visits(db, config)
    corpus = load_corpus(dataset, config)
    assert len(checks) == 6
    for protocol, told in (("loo", lambda c: c.taught), ("lopo", lambda c: c.untaught)):
        # nothing timed: the answers are the same, and each timed frame is extracted again
        runs = run_protocol(corpus, config, protocol, pruned=(True,), timing_frames=0)
        bench = {(q["place"], q["visit"]): q for q in runs[0]["queries"]}
        for c in checks:
            q, t = bench[(c.place, c.visit)], told(c)
            first = q["confident"] or {}
            assert (t.answer, t.confident, t.frame) == (
                q["final_ranking"][0] if q["final_ranking"] else None,
                first.get("place"),
                first.get("frame"),
            ), (protocol, c)
    # the synthetic rooms do not look alike
    assert all(c.taught.confident == c.place and c.lookalike is None for c in checks)
    assert [] == lookalikes(checks, {})


@pytest.fixture(scope="module")
def twins_file(tmp_path_factory, panos):
    """room0 taught twice, room1 once, and `annex`: room0's walls seen again, taught once
    as another place (an open plan's other end, a look-alike). Extracted once (4-5 s)."""
    path = tmp_path_factory.mktemp("twins") / "k.sqlite"
    with KeypointDB(path) as db:
        room0 = panos["room0"]
        db.add_visit("room0", "A", sweep_frames(room0))
        db.add_visit("room0", "B", sweep_frames(visit_of(room0, 37.0, seed=1)))
        db.add_visit("room1", "A", sweep_frames(panos["room1"]))
        db.add_visit("annex", "A", sweep_frames(visit_of(room0, -80.0, seed=2)))
    return path


@pytest.fixture
def twins(tmp_path, twins_file):
    """`twins_file`'s copy for a test, which may change it (`db area`)."""
    path = tmp_path / "k.sqlite"
    shutil.copy(twins_file, path)
    return path


def test_a_place_taught_once_is_left_out_whole_and_its_look_alike_named(twins):
    with KeypointDB(twins, create=False) as db:
        checks = {(c.place, c.visit): c for c in check_visits(db, preset("default"))}
    annex, room1 = checks[("annex", "A")], checks[("room1", "A")]
    assert annex.taught is None and annex.lookalike == "room0" and not annex.mistaken
    assert room1.taught is None and room1.lookalike is None  # nothing like it
    for v in ("A", "B"):
        # with room0 left out, its walls are the annex's; taught, the annex holds them too,
        # so the visit is not sure which, but never sure of the annex
        c = checks[("room0", v)]
        assert c.lookalike == "annex" and c.taught is not None
        assert c.taught.confident in ("room0", None)
    (pair,) = lookalikes(list(checks.values()), {})
    assert ("annex", "room0") == pair.places and () == pair.mistaken
    assert {"annex/A", "room0/A", "room0/B"} == set(pair.visits) and not pair.same_area


def test_a_mistake_with_its_place_taught_comes_first():
    from vision.lookalikes import Told, VisitCheck

    sure = Told("b", 0.1, "b", 3)
    checks = [
        VisitCheck("a", "1", sure, sure),  # told b though a was taught: a mistake
        VisitCheck("c", "1", None, Told("d", 0.1, "d", 4)),
        VisitCheck("c", "2", None, Told("d", 0.2, "d", 5)),
        VisitCheck("e", "1", Told("e", 0.1, "e", 2), Told("f", 0.9, None, None)),
    ]
    pairs = lookalikes(checks, {"c": "open", "d": "open"})
    assert [("a", "b"), ("c", "d")] == [p.places for p in pairs]
    assert (("a/1",), ("a/1",), False) == (pairs[0].visits, pairs[0].mistaken, pairs[0].same_area)
    assert (("c/1", "c/2"), (), True) == (pairs[1].visits, pairs[1].mistaken, pairs[1].same_area)


def test_the_command_line_suggests_an_area_then_says_it_is_one(twins, capsys):
    db = str(twins)
    assert 0 == offload(["db", "lookalikes", "--db", db])
    out = capsys.readouterr().out
    assert "annex/A (its place's only visit): its place left out, told room0 after" in out
    assert "<- a look-alike" in out and "<- a mistake" not in out
    assert "room1/A (its place's only visit): its place left out, unknown (best " in out
    assert "annex ~ room0: its place left out, annex/A, room0/A, room0/B told the other" in out
    assert f"`offload db area annex room0 --area NAME --db {db}`" in out
    assert 0 == offload(["db", "area", "annex", "room0", "--area", "hall", "--db", db])
    capsys.readouterr()
    assert 0 == offload(["db", "lookalikes", "--db", db, "--json"])
    got = json.loads(capsys.readouterr().out)
    assert got["hfov_deg"] == preset("default").votes.hfov_deg
    (pair,) = got["lookalikes"]
    assert ["annex", "room0"] == pair["places"] and pair["same_area"]
    annex = next(v for v in got["visits"] if v["place"] == "annex")
    assert annex["taught"] is None and annex["untaught"]["confident"] == "room0"
    assert "room0" == annex["lookalike"] and not annex["mistaken"]
    assert 0 == offload(["db", "lookalikes", "--db", db])
    assert "one area already (hall): the robot is sure of the area" in capsys.readouterr().out


def test_one_place_has_nothing_to_be_told_for(tmp_path, capsys):
    path = tmp_path / "k.sqlite"
    with KeypointDB(path) as db:
        db.add_visit("room0", "A", sweep_frames(make_pano(5)))
    assert 0 == offload(["db", "lookalikes", "--db", str(path)])
    assert "fewer than two places: nothing to tell apart" in capsys.readouterr().out


def test_a_database_extracted_otherwise_is_refused_by_name(imported, capsys):
    with KeypointDB(imported, create=False) as db, pytest.raises(DatabaseError, match=r"k\.sqlite"):
        check_visits(db, preset("thesis"))
    assert 2 == offload(["db", "lookalikes", "--db", str(imported), "--config", "thesis"])
    assert "offload db reextract" in capsys.readouterr().err


def test_a_missing_database_is_refused(tmp_path, capsys):
    assert 2 == offload(["db", "lookalikes", "--db", str(tmp_path / "none.sqlite")])
    assert "none.sqlite" in capsys.readouterr().err


def test_only_the_places_asked_for_are_checked(twins, capsys):
    db = str(twins)
    assert 0 == offload(["db", "lookalikes", "--db", db, "--place", "annex", "--json"])
    got = json.loads(capsys.readouterr().out)
    assert [("annex", "A")] == [(v["place"], v["visit"]) for v in got["visits"]]
    assert ["annex", "room0"] == got["lookalikes"][0]["places"]
    assert 2 == offload(["db", "lookalikes", "--db", db, "--place", "hall"])
    assert "no place 'hall' in" in capsys.readouterr().err


def test_the_area_command_pastes_as_it_is_printed(twins, tmp_path, capsys):
    """A database named with a space: the suggested `offload db area` command is quoted
    for a shell, so it splits into the very arguments it names, and runs."""
    import shlex

    db = tmp_path / "my lab.sqlite"
    shutil.copy(twins, db)
    assert 0 == offload(["db", "lookalikes", "--db", str(db)])
    out = capsys.readouterr().out
    command = out.split("`offload db area ")[1].split("`")[0]
    args = shlex.split(command)
    assert ["annex", "room0", "--area", "NAME", "--db", str(db)] == args
    assert 0 == offload(["db", "area", *args[:2], "--area", "open plan", "--db", args[-1]])
    assert "open plan: annex, room0" in capsys.readouterr().out


def test_a_visit_told_another_place_though_its_own_was_taught_asks_where_it_was(
    tmp_path, panos, capsys
):
    """room1/B taught with the robot in room0: told room0 even with room1/A taught. The
    likelier cause is the room, so `lookalikes` asks that first and prints the removal
    (runnable as printed), then the area."""
    import shlex

    path = tmp_path / "k.sqlite"
    with KeypointDB(path) as db:
        db.add_visit("room0", "A", sweep_frames(panos["room0"]))
        db.add_visit("room1", "A", sweep_frames(panos["room1"]))
        db.add_visit("room1", "B", sweep_frames(visit_of(panos["room0"], 37.0, seed=1)))
    assert 0 == offload(["db", "lookalikes", "--db", str(path)])
    out = capsys.readouterr().out
    asked = "Was the robot in room1 when room1/B was taught? It looks like room0.\n"
    assert asked in out, out
    remove = out.split("If not, `offload db remove ")[1].split("`")[0]
    assert f"`offload db area room0 room1 --area NAME --db {path}`" in out
    assert 0 == offload(["db", "remove", *shlex.split(remove)])
    with KeypointDB(path, create=False) as db:
        assert [("room0", "A"), ("room1", "A")] == db.visits()
