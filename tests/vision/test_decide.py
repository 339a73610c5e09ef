"""The decision rule after each frame: confident, not yet, or unknown at the end."""

import pytest
from pydantic import ValidationError

from vision.config import DecideConfig, VisionConfig, preset
from vision.decide import decide

RULE = DecideConfig(max_ratio=0.3, min_frames=2, min_best_score=30.0, min_agreement=0.6)


def _called(value):
    calls = []

    def agreement():
        calls.append(1)
        return value

    return agreement, calls


def test_a_clear_lead_with_agreeing_matches_is_confident():
    """kitchen 100, hall 20: ratio 0.2 < 0.3, 100 >= 30 votes, frame 2, 0.9 of the
    kitchen visit's matches agree."""
    d = decide({"kitchen": 100.0, "hall": 20.0}, 2, RULE, agreement=lambda: 0.9)
    assert ("confident", "kitchen", 0.2) == (d.status, d.best_place, round(d.ratio, 6))
    assert abs(d.confidence - 0.8) < 1e-9


def test_each_condition_of_the_rule_holds_it_back():
    scores = {"kitchen": 100.0, "hall": 20.0}
    assert "not_yet" == decide(scores, 1, RULE, agreement=lambda: 0.9).status  # frame 1
    assert "not_yet" == decide({"kitchen": 100.0, "hall": 40.0}, 2, RULE).status  # 0.4
    assert "not_yet" == decide({"kitchen": 25.0, "hall": 5.0}, 2, RULE).status  # 25 < 30
    assert "not_yet" == decide(scores, 2, RULE, agreement=lambda: 0.5).status  # 0.5 < 0.6
    # a scorer that cannot say how its matches agree gives no confident answer
    assert "not_yet" == decide(scores, 2, RULE, agreement=lambda: None).status
    assert "not_yet" == decide(scores, 2, RULE).status


def test_the_agreement_is_asked_for_only_where_the_rest_of_the_rule_holds():
    agreement, calls = _called(0.9)
    decide({"kitchen": 100.0, "hall": 40.0}, 2, RULE, agreement=agreement)
    assert [] == calls
    decide({"kitchen": 100.0, "hall": 20.0}, 2, RULE, agreement=agreement)
    assert [1] == calls
    # a rule without min_agreement never asks
    thesis = preset("thesis").decide
    agreement, calls = _called(0.0)
    assert "confident" == decide({"a": 10.0, "b": 1.0}, 1, thesis, agreement=agreement).status
    assert [] == calls


def test_a_sweep_that_ends_unsure_answers_unknown():
    d = decide({"kitchen": 100.0, "hall": 60.0}, 36, RULE, final=True, agreement=lambda: 0.9)
    assert ("unknown", "kitchen") == (d.status, d.best_place)
    assert decide({}, 36, RULE, final=True).best_place is None


def test_agreement_is_refused_where_the_scorer_has_none():
    """Only the planar votes say how a visit's matches agree: asking the thesis model
    for it is an error naming the settings, not a localiser that is never sure."""
    with pytest.raises(ValidationError, match=r"min_agreement needs score\.model 'votes'"):
        VisionConfig(decide=DecideConfig(min_agreement=0.5))
