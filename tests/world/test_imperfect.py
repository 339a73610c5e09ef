"""Robot imperfections: seeded, repeatable, and of the documented size."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from hal.world.imperfect import Imperfections, apply_photometric, plan_sweep


def test_seeded_sweep_plan_repeats() -> None:
    """Two sweeps planned from the same seed have the same true headings, tilt and roll."""
    imp = Imperfections()
    assert plan_sweep(np.random.default_rng(5), imp) == plan_sweep(np.random.default_rng(5), imp)


def test_start_heading_is_never_a_multiple_of_ten() -> None:
    """Random start headings stay at least 1 deg away from every multiple of 10."""
    imp = Imperfections()
    starts = [plan_sweep(np.random.default_rng(s), imp).start_heading_deg for s in range(200)]
    assert all(1.0 <= h % 10.0 <= 9.0 for h in starts)


def test_rotation_error_has_the_set_bias_and_spread() -> None:
    """Over many steps the per-step error averages the bias with about the set spread."""
    imp = Imperfections(rotation_sd_deg=1.0, rotation_bias_deg=0.3)
    steps = []
    for s in range(60):
        h = np.unwrap(np.radians(plan_sweep(np.random.default_rng(s), imp).headings_deg))
        steps.extend(np.degrees(np.diff(h)) - 10.0)
    assert (0.3, 1.0) == (round(float(np.mean(steps)), 1), round(float(np.std(steps)), 1))


def test_perfect_robot_turns_exactly_ten_degrees() -> None:
    """With no imperfections the sweep is 0, 10, ... 350 with no tilt."""
    plan = plan_sweep(np.random.default_rng(1), Imperfections.none())
    assert ([float(k * 10) for k in range(36)], 0.0, 0.0) == (
        plan.headings_deg,
        plan.pitch_deg,
        plan.roll_deg,
    )


def test_photometric_changes_repeat_with_the_seed() -> None:
    """The same seed gives the same noisy, re-exposed JPEG frame, byte for byte."""
    img = np.full((48, 64, 3), 120, np.uint8)
    img[10:30, 10:40] = 30
    a = apply_photometric(img, np.random.default_rng(3), Imperfections())
    b = apply_photometric(img, np.random.default_rng(3), Imperfections())
    assert a.tobytes() == b.tobytes()


def test_motion_blur_only_while_moving() -> None:
    """A sharp edge is smeared only when the robot is moving."""
    img = np.zeros((20, 40, 3), np.uint8)
    img[:, 20:] = 255
    imp = Imperfections.none().model_copy(update={"motion_blur_px": 9.0})
    still = apply_photometric(img, np.random.default_rng(0), imp, moving=False)
    moving = apply_photometric(img, np.random.default_rng(0), imp, moving=True)
    assert (0, True) == (
        int(np.abs(still.astype(int) - img).max()),
        0 < int(moving[10, 18, 0]) < 255,
    )


def test_non_finite_setting_is_refused() -> None:
    """A NaN rotation bias (no range check of its own) is a validation error naming it."""
    with pytest.raises(ValidationError, match="rotation_bias_deg"):
        Imperfections(rotation_bias_deg=float("nan"))
