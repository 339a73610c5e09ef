"""The decision rule after each frame: confident, not yet, or unknown at the end."""

import pytest
from pydantic import ValidationError

from vision.config import DecideConfig, VisionConfig, preset
from vision.decide import Evidence, decide

RULE = DecideConfig(max_ratio=0.3, min_frames=2, min_best_score=30.0, min_agreement=0.6)


def _called(value):
    calls = []

    def evidence():
        calls.append(1)
        return value

    return evidence, calls


WIDE = Evidence(agreement=0.9, view_deg=120.0)


def test_a_clear_lead_with_agreeing_matches_is_confident():
    """kitchen 100, hall 20: ratio 0.2 < 0.3, 100 >= 30 votes, frame 2, 0.9 of the
    kitchen visit's matches agree."""
    d = decide({"kitchen": 100.0, "hall": 20.0}, 2, RULE, evidence=lambda: WIDE)
    assert ("confident", "kitchen", 0.2) == (d.status, d.best_place, round(d.ratio, 6))
    assert abs(d.confidence - 0.8) < 1e-9
    # the evidence the rule asked for travels with the decision
    assert (0.9, 120.0) == (d.agreement, d.view_deg)
    far = decide({"kitchen": 100.0, "hall": 40.0}, 2, RULE, evidence=lambda: WIDE)
    assert (None, None) == (far.agreement, far.view_deg)


def test_each_condition_of_the_rule_holds_it_back():
    scores = {"kitchen": 100.0, "hall": 20.0}
    assert "not_yet" == decide(scores, 1, RULE, evidence=lambda: WIDE).status  # frame 1
    assert "not_yet" == decide({"kitchen": 100.0, "hall": 40.0}, 2, RULE).status  # 0.4
    assert "not_yet" == decide({"kitchen": 25.0, "hall": 5.0}, 2, RULE).status  # 25 < 30
    few_agree = Evidence(agreement=0.5, view_deg=120.0)  # 0.5 < 0.6
    assert "not_yet" == decide(scores, 2, RULE, evidence=lambda: few_agree).status
    # a scorer that cannot say how its matches agree gives no confident answer
    assert "not_yet" == decide(scores, 2, RULE, evidence=lambda: None).status
    assert "not_yet" == decide(scores, 2, RULE).status


def test_the_agreement_is_asked_for_only_where_the_rest_of_the_rule_holds():
    evidence, calls = _called(WIDE)
    decide({"kitchen": 100.0, "hall": 40.0}, 2, RULE, evidence=evidence)
    assert [] == calls
    decide({"kitchen": 100.0, "hall": 20.0}, 2, RULE, evidence=evidence)
    assert [1] == calls
    # a rule without min_agreement or min_view_deg never asks
    thesis = preset("thesis").decide
    evidence, calls = _called(Evidence(0.0, 0.0))
    assert "confident" == decide({"a": 10.0, "b": 1.0}, 1, thesis, evidence=evidence).status
    assert [] == calls


def test_a_sweep_that_ends_unsure_answers_unknown():
    d = decide({"kitchen": 100.0, "hall": 60.0}, 36, RULE, final=True, evidence=lambda: WIDE)
    assert ("unknown", "kitchen") == (d.status, d.best_place)
    assert decide({}, 36, RULE, final=True).best_place is None


def test_a_narrow_view_holds_a_cautious_rule_back():
    """cautious asks the agreeing matches to span 60 deg of the sweep: 45 deg of a
    doorway's look-alike is not yet enough, however well they agree."""
    # (on one frame: the two frames in a row it also asks are below)
    rule = preset("cautious").decide.model_copy(update={"hold_frames": 1})
    scores = {"kitchen": 100.0, "hall": 20.0}
    assert 60.0 == rule.min_view_deg
    assert "not_yet" == decide(scores, 5, rule, evidence=lambda: Evidence(0.95, 45.0)).status
    assert "confident" == decide(scores, 8, rule, evidence=lambda: Evidence(0.95, 60.0)).status
    # a rule without min_view_deg decides on the narrow view
    assert "confident" == decide(scores, 5, RULE, evidence=lambda: Evidence(0.95, 45.0)).status


def test_default_waits_for_the_wide_view_only_where_the_race_is_close():
    """default asks cautious's 60 deg of view unless the best place is far ahead (ratio
    below 0.15): kitchen 100 against hall 14 decides on 45 deg of a view, against hall
    20 (ratio 0.2) it waits for 60 deg; cautious waits either way."""
    rule = preset("default").decide.model_copy(update={"hold_frames": 1})
    assert (60.0, 0.15) == (rule.min_view_deg, rule.view_waived_below)
    narrow, wide = (lambda: Evidence(0.95, 45.0)), (lambda: Evidence(0.95, 60.0))
    far_ahead, close = {"kitchen": 100.0, "hall": 14.0}, {"kitchen": 100.0, "hall": 20.0}
    assert "confident" == decide(far_ahead, 3, rule, evidence=narrow).status
    assert "not_yet" == decide(close, 3, rule, evidence=narrow).status
    assert "confident" == decide(close, 5, rule, evidence=wide).status
    # exactly at the threshold the view is asked (below, not at or below, is far ahead)
    assert "not_yet" == decide({"kitchen": 100.0, "hall": 15.0}, 3, rule, evidence=narrow).status
    cautious = preset("cautious").decide.model_copy(update={"hold_frames": 1})
    assert "not_yet" == decide(far_ahead, 3, cautious, evidence=narrow).status
    # the area's ratio is judged alike: sure of the area far ahead of the rest
    areas = {"kitchen": "ground", "dining": "ground"}
    split = {"kitchen": 100.0, "dining": 90.0, "hall": 10.0}
    d = decide(split, 3, rule, evidence=narrow, areas=areas)
    assert (d.status, d.area_safe) == ("not_yet", True)


def test_default_asks_the_rule_to_hold_on_two_frames_in_a_row_for_one_place():
    """hold_frames 2: frame 2 holds for the kitchen (held 1, not yet), frame 3 again
    (held 2, confident); had frame 2 named the hall, frame 3 starts the count again; a
    frame where the rule fails starts it from 0. The area counts alike."""
    rule = preset("default").decide
    assert (2, 1) == (rule.hold_frames, preset("thesis").decide.hold_frames)
    kitchen, hall = {"kitchen": 100.0, "hall": 20.0}, {"hall": 100.0, "kitchen": 20.0}
    d2 = decide(kitchen, 2, rule, evidence=lambda: WIDE)
    d3 = decide(kitchen, 3, rule, evidence=lambda: WIDE, previous=d2)
    assert [("not_yet", 1, False), ("confident", 2, True)] == [
        (d.status, d.held_frames, d.safe) for d in (d2, d3)
    ]
    h2 = decide(hall, 2, rule, evidence=lambda: WIDE)
    assert 1 == decide(kitchen, 3, rule, evidence=lambda: WIDE, previous=h2).held_frames
    unsure = decide({"kitchen": 100.0, "hall": 50.0}, 3, rule, evidence=lambda: WIDE, previous=d2)
    assert (0, "not_yet") == (unsure.held_frames, unsure.status)
    # the final decision after the last frame is judged with the frame before it
    end = decide(kitchen, 3, rule, final=True, evidence=lambda: WIDE, previous=d2)
    assert ("confident", 2) == (end.status, end.held_frames)
    # an area: kitchen and dining split the votes, the area holds on frames 3 and 4
    split = {"kitchen": 100.0, "dining": 80.0, "hall": 20.0}
    a3 = decide(split, 3, rule, evidence=lambda: WIDE, areas=AREAS)
    a4 = decide(split, 4, rule, evidence=lambda: WIDE, areas=AREAS, previous=a3)
    assert [(1, False, False), (2, True, False)] == [
        (d.area_held_frames, d.area_safe, d.safe) for d in (a3, a4)
    ]


def test_evidence_is_refused_where_the_scorer_has_none():
    """Only the planar votes say how a visit's matches agree: asking the thesis model
    for it is an error naming the settings, not a localiser that is never sure."""
    with pytest.raises(ValidationError, match=r"min_agreement needs score\.model 'votes'"):
        VisionConfig(decide=DecideConfig(min_agreement=0.5))
    with pytest.raises(ValidationError, match=r"min_view_deg needs score\.model 'votes'"):
        VisionConfig(decide=DecideConfig(min_view_deg=90))


AREAS = {"kitchen": "open plan", "dining": "open plan"}


def test_an_area_is_sure_where_its_places_split_the_votes():
    """kitchen 100, dining 80 (one open plan), hall 20: the place is not sure (ratio 0.8)
    but the area is (hall / kitchen = 0.2 < 0.3), with the same evidence asked once."""
    evidence, calls = _called(WIDE)
    scores = {"kitchen": 100.0, "dining": 80.0, "hall": 20.0}
    d = decide(scores, 3, RULE, evidence=evidence, areas=AREAS)
    assert ("not_yet", False) == (d.status, d.safe)
    assert ("open plan", 0.2, True) == (d.area, round(d.area_ratio, 6), d.area_safe)
    assert [1] == calls
    # the rest of the rule holds the area back too
    assert not decide(scores, 3, RULE, evidence=lambda: Evidence(0.5, 120.0), areas=AREAS).area_safe
    near = {"kitchen": 100.0, "dining": 80.0, "hall": 40.0}  # 0.4
    assert not decide(near, 3, RULE, evidence=lambda: WIDE, areas=AREAS).area_safe


def test_a_place_without_an_area_answers_none_and_a_sure_place_is_a_sure_area():
    d = decide({"hall": 100.0, "kitchen": 20.0}, 3, RULE, evidence=lambda: WIDE, areas=AREAS)
    assert ("confident", None, False) == (d.status, d.area, d.area_safe)
    d = decide({"kitchen": 100.0, "hall": 20.0}, 3, RULE, evidence=lambda: WIDE, areas=AREAS)
    assert ("confident", "open plan", True) == (d.status, d.area, d.area_safe)


@pytest.mark.parametrize("config", ["default", "cautious", "thesis"])
def test_nothing_is_told_with_confidence_against_one_place(config: str) -> None:
    """Against kitchen alone the ratio is 0 whatever the robot sees (no next-best): every
    frame, the last too, says not yet or unknown, with kitchen its best guess. The demo
    world's rooms shown to another taught alone were told it 63 times in 90 before."""
    rule = preset(config).decide
    d = None
    for frame in range(1, 37):
        d = decide({"kitchen": 10.0 * frame}, frame, rule, evidence=lambda: WIDE, previous=d)
        assert ("not_yet", False, "kitchen", 0.0) == (d.status, d.safe, d.best_place, d.ratio)
    last = decide({"kitchen": 400.0}, 36, rule, final=True, evidence=lambda: WIDE)
    assert ("unknown", "kitchen") == (last.status, last.best_place)
    # one rival, however weak, is a runner-up
    two = {"kitchen": 400.0, "hall": 4.0}
    d = decide(two, 35, rule, evidence=lambda: WIDE)
    d = decide(two, 36, rule, evidence=lambda: WIDE, previous=d)
    assert ("confident", "kitchen") == (d.status, d.best_place)


def test_an_area_holding_every_place_is_never_sure() -> None:
    """kitchen and dining, the only places, both in one open plan: no place outside the area
    to compare with, so the area is not sure however the votes fall; the place itself still
    has its runner-up."""
    scores = {"kitchen": 100.0, "dining": 10.0}
    d = decide(scores, 3, RULE, evidence=lambda: WIDE, areas=AREAS)
    assert ("confident", "open plan", True) == (d.status, d.area, d.area_safe)  # sure of kitchen
    split = {"kitchen": 100.0, "dining": 80.0}
    d = decide(split, 3, RULE, evidence=lambda: WIDE, areas=AREAS)
    assert ("not_yet", "open plan", 0.0, False) == (d.status, d.area, d.area_ratio, d.area_safe)
