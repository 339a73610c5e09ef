"""The benchmark's check of a wrong answer against where the places were taught."""

from pathlib import Path

from vision.bench_corpus import Corpus, Fold
from vision.bench_judge import nearest_taught, summarise
from vision.dataset import VisitDir


def _visit(place: str, visit: str, x: float, y: float | None = 0.0) -> VisitDir:
    truth = {} if y is None else {"world_x_m": x, "world_y_m": y}
    return VisitDir(place, visit, Path("."), (), truth)


def _corpus(visits: list[VisitDir]) -> Corpus:
    return Corpus(visits, {}, {})


def test_distances_to_the_nearest_stored_visit_of_each_place():
    """Query at x = 0: its own place was taught 2 m and 5 m away, the answer 1 m away."""
    visits = [
        _visit("kitchen", "q", 0.0),
        _visit("kitchen", "a", 2.0),
        _visit("kitchen", "b", 5.0),
        _visit("dining", "c", 0.6, 0.8),
    ]
    corpus = _corpus(visits)
    fold = Fold("kitchen/q", [("kitchen", "a"), ("kitchen", "b"), ("dining", "c")], [])
    got = nearest_taught(corpus, fold, ("kitchen", "q"), "dining")
    assert {"nearest_own_m": 2.0, "nearest_answer_m": 1.0, "nearest_place": "dining"} == got


def test_without_positions_there_is_no_distance():
    visits = [_visit("kitchen", "q", 0.0, None), _visit("kitchen", "a", 2.0)]
    fold = Fold("kitchen/q", [("kitchen", "a")], [])
    got = nearest_taught(_corpus(visits), fold, ("kitchen", "q"), "kitchen")
    assert {"nearest_own_m": None, "nearest_answer_m": None, "nearest_place": None} == got


def _result(correct: bool, own: float | None, answer: float | None) -> dict:
    return {
        "correct": correct,
        "confident": None,
        "heading_error_deg": None,
        "nearest_own_m": own,
        "nearest_answer_m": answer,
    }


def test_summary_counts_wrong_answers_taught_nearer():
    """Two wrong answers name a place taught nearer than (or as near as) the query's own,
    one names a farther place; right answers never count."""
    results = [
        _result(False, 2.0, 1.0),
        _result(False, 1.5, 1.5),
        _result(False, 1.0, 3.0),
        _result(True, 1.0, 1.0),
        _result(False, None, None),
    ]
    assert 2 == summarise(results, 0)["wrong_answer_taught_nearer"]


def test_the_nearest_taught_place_is_reported_and_counted():
    """The query at x = 0 stands nearest to dining's visit (1 m), not its own (2 m): the
    reference names dining; a query whose own place is nearest counts."""
    visits = [
        _visit("kitchen", "q", 0.0),
        _visit("kitchen", "a", 2.0),
        _visit("dining", "c", 0.6, 0.8),
    ]
    fold = Fold("kitchen/q", [("kitchen", "a"), ("dining", "c")], [])
    got = nearest_taught(_corpus(visits), fold, ("kitchen", "q"), "kitchen")
    assert "dining" == got["nearest_place"]
    results = [
        {**_result(True, 2.0, 2.0), "place": "kitchen", "nearest_place": "dining"},
        {**_result(True, 1.0, 1.0), "place": "hall", "nearest_place": "hall"},
        {**_result(False, 1.0, 3.0), "place": "attic", "nearest_place": "attic"},
    ]
    assert 2 == summarise(results, 0)["nearest_place_top1"]
    assert summarise([_result(True, None, None)], 0)["nearest_place_top1"] is None


def test_places_on_another_level_are_not_near():
    """A multi-floor house: the bedroom upstairs stands right above the query, but only
    the places on the query's own floor compare."""
    visits = [
        _visit("kitchen", "q", 0.0),
        _visit("kitchen", "a", 2.0),
        _visit("bedroom", "b", 0.1),
        _visit("hall", "c", 1.0),
    ]
    for v, level in zip(visits, ("floor_01", "floor_01", "floor_02", "floor_01"), strict=True):
        v.truth["level"] = level
    fold = Fold("kitchen/q", [("kitchen", "a"), ("bedroom", "b"), ("hall", "c")], [])
    got = nearest_taught(_corpus(visits), fold, ("kitchen", "q"), "bedroom")
    assert {"nearest_own_m": 2.0, "nearest_answer_m": None, "nearest_place": "hall"} == got
