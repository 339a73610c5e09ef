"""The offload tests' own helpers behave as the tests rely on."""

from __future__ import annotations

from tests.offload.conftest import same_decision

DECISION = {
    "frame_count": 8,
    "scores": {"kitchen": 301.0, "office": 82.0},
    "ranking": ["kitchen", "office"],
    "best_place": "kitchen",
    "ratio": 0.27,
    "status": "confident",
    "safe": True,
    "heading_deg": 77.0,
}


def test_same_decision_takes_float_noise_on_the_heading() -> None:
    """Headings 1e-8 deg apart (two workers' float noise) are the same decision."""
    assert same_decision(DECISION, {**DECISION, "heading_deg": 77.0 + 1e-8})


def test_same_decision_tells_another_heading() -> None:
    """Headings a tenth of a degree apart are not the same decision."""
    assert not same_decision(DECISION, {**DECISION, "heading_deg": 77.1})
