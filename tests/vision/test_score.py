"""The thesis's equations, against hand-computed numbers."""

import numpy as np
import pytest

from vision.score import (
    cumulative_scores,
    largest_empty_arc,
    next_best_ratio,
    orientation_score,
    place_score,
    ranking,
    spread_factor,
    top_headings,
    visit_score,
)


def test_orientation_score_is_matches_over_keypoints():
    """m > 3: m / k (4 of 10 -> 0.4)."""
    assert 0.4 == orientation_score(4, 10)


def test_orientation_score_needs_more_than_min_matches():
    """m = 3 is not more than min_matches 3: score 0."""
    assert 0.0 == orientation_score(3, 10)


def test_orientation_score_min_matches_is_a_setting():
    """min_matches 1: two matches of 8 keypoints score 0.25."""
    assert 0.25 == orientation_score(2, 8, min_matches=1)


def test_orientation_score_of_an_empty_set_is_zero():
    """A set without keypoints never scores (no division by zero)."""
    assert 0.0 == orientation_score(0, 0)


def test_orientation_score_vectorised():
    """Arrays of m and k give the scores element by element."""
    assert [0.5, 0.0, 1.0] == list(orientation_score(np.array([5, 2, 4]), np.array([10, 4, 4])))


def test_orientation_score_thesis_bug_exceeds_one():
    """Without suppression 11 matches of 4 keypoints give the thesis's 2.75."""
    assert 2.75 == orientation_score(11, 4)


def test_spread_three_adjoining_headings_is_one():
    """0, 10, 20: largest empty arc 340 = d_max -> 1.0."""
    assert 1.0 == spread_factor([0, 10, 20])


def test_spread_three_even_headings_is_half():
    """0, 120, 240: d = d_min = 120 -> 0.5."""
    assert 0.5 == spread_factor([0, 120, 240])


def test_spread_three_headings_in_between():
    """0, 10, 100: d = 260 -> 0.5 + 0.5 * 140 / 220."""
    assert 0.5 + 0.5 * 140 / 220 == pytest.approx(spread_factor([0, 10, 100]))


def test_spread_wraps_around_north():
    """350, 0, 10 adjoin across 0 deg -> 1.0."""
    assert 1.0 == spread_factor([350, 0, 10])


def test_spread_two_headings_adjoining():
    """n = 2, 0 and 10: d = 350 = d_max -> 1.0."""
    assert 1.0 == spread_factor([0, 10])


def test_spread_two_headings_opposite():
    """n = 2, 0 and 180: d = 180 = d_min -> 0.5."""
    assert 0.5 == spread_factor([0, 180])


def test_spread_two_headings_quarter():
    """n = 2, 0 and 90: d = 270 -> 0.5 + 0.5 * 90 / 170."""
    assert 0.5 + 0.5 * 90 / 170 == pytest.approx(spread_factor([0, 90]))


def test_spread_one_or_no_heading_is_one():
    """n = 1 and n = 0: 1.0."""
    assert (1.0, 1.0) == (spread_factor([250]), spread_factor([]))


def test_spread_step_is_a_setting():
    """step 15: 0, 15, 30 adjoin -> d = 330 = d_max -> 1.0."""
    assert 1.0 == spread_factor([0, 15, 30], step_deg=15)


def test_largest_empty_arc():
    """0, 10, 100: gaps 10, 90, 260 -> 260."""
    assert 260.0 == largest_empty_arc([100, 0, 10])


def test_top_headings_ignore_zero_scores():
    """Only non-zero scores count, best first."""
    assert [20.0, 0.0] == top_headings(np.array([0.2, 0.0, 0.5, 0.0]), np.array([0.0, 10, 20, 30]))


def test_visit_score_is_spread_times_sum():
    """0.5@0, 0.3@10, 0.2@180, 0.1@90: top three 0, 10, 180 -> d 180 -> spread 0.63636;
    sum 1.1 -> 0.7."""
    s = visit_score(np.array([0.5, 0.3, 0.2, 0.1]), np.array([0.0, 10, 180, 90]))
    assert 0.7 == pytest.approx(s)


def test_visit_score_without_spread_is_the_sum():
    """spread off: the plain sum."""
    assert 1.1 == pytest.approx(
        visit_score(np.array([0.5, 0.3, 0.2, 0.1]), np.array([0.0, 10, 180, 90]), use_spread=False)
    )


def test_place_score_sums_visits_by_default():
    """Thesis: visits summed."""
    assert 0.9 == pytest.approx(place_score([0.4, 0.5]))


def test_place_score_best_visit():
    """combine max: the best visit."""
    assert 0.5 == place_score([0.4, 0.5], "max")


def test_cumulative_scores_sum_frames():
    """Cumulative place score = sum over frames."""
    assert {"a": 3.0, "b": 1.5} == cumulative_scores([{"a": 1.0, "b": 0.5}, {"a": 2.0, "b": 1.0}])


def test_next_best_ratio():
    """best 4, next 1 -> 0.25."""
    assert 0.25 == next_best_ratio({"a": 1.0, "b": 4.0, "c": 0.5})


def test_next_best_ratio_undefined_without_score():
    """All zero: no ratio yet."""
    assert next_best_ratio({"a": 0.0, "b": 0.0}) is None


def test_ranking_breaks_ties_by_name():
    """Equal scores rank alphabetically."""
    assert ["b", "a", "c"] == ranking({"a": 1.0, "b": 2.0, "c": 1.0})
