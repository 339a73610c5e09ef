"""The order a sweep takes its headings in (robotd.order)."""

import pytest

from robotd.errors import ConfigError
from robotd.order import sweep_order


def test_one_step_at_a_time_is_the_thesis_sweep():
    assert sweep_order(36, 10.0) == list(range(36))


def test_coarse_first_looks_round_then_fills_in_between():
    order = sweep_order(36, 10.0, 30.0)
    assert order[:12] == [0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, 33]
    assert order[12:15] == [1, 4, 7]
    assert order[24:] == [2, 5, 8, 11, 14, 17, 20, 23, 26, 29, 32, 35]
    assert sorted(order) == list(range(36))  # every heading once


def test_a_short_sweep_keeps_its_frames():
    assert sweep_order(8, 10.0, 40.0) == [0, 4, 1, 5, 2, 6, 3, 7]


@pytest.mark.parametrize("coarse", [25.0, 5.0])
def test_a_coarse_step_that_is_no_multiple_of_the_step_is_refused(coarse):
    with pytest.raises(ConfigError, match=f"coarse_deg {coarse:g} is not a multiple"):
        sweep_order(36, 10.0, coarse)
