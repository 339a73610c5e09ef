"""The decision after each frame: the ranking, how sure it is, and whether it is safe to stop.

A decision is `confident` once the rule of `DecideConfig` holds; until then `not_yet`; a
sweep that ends without a confident decision answers `unknown` (never a guess the robot
would act on).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, NamedTuple

from pydantic import BaseModel, ConfigDict

from vision.config import DecideConfig
from vision.score import next_best_ratio, ranking

Status = Literal["not_yet", "confident", "unknown"]


class Decision(BaseModel):
    """The incremental decision after `frame_count` frames of a sweep."""

    model_config = ConfigDict(frozen=True)
    frame_count: int
    scores: dict[str, float]
    ranking: list[str]
    best_place: str | None
    ratio: float | None
    status: Status
    safe: bool
    confidence: float
    heading_deg: float | None = None
    # the best visit's evidence (vision.decide.Evidence), where the rule asked for it
    agreement: float | None = None
    view_deg: float | None = None
    timings_ms: dict[str, float] = {}


def confidence_of(ratio: float | None) -> float:
    """1 - next-best/best: 0 when two places tie, 1 when only one place scores."""
    return 0.0 if ratio is None else max(0.0, min(1.0, 1.0 - ratio))


class Evidence(NamedTuple):
    """How the best visit's matches (every frame so far) support it (vision.votes):
    the fraction that agree on its turn and translation direction, and how wide a view
    (degrees of the sweep's azimuth) those agreeing matches span."""

    agreement: float
    view_deg: float


def _holds(rule: DecideConfig, e: Evidence | None) -> bool:
    return e is not None and e.agreement >= rule.min_agreement and e.view_deg >= rule.min_view_deg


def decide(
    scores: dict[str, float],
    frame_count: int,
    rule: DecideConfig,
    final: bool = False,
    heading_deg: float | None = None,
    timings_ms: dict[str, float] | None = None,
    evidence: Callable[[], Evidence | None] | None = None,
) -> Decision:
    """Apply the decision rule to the cumulative scores after `frame_count` frames;
    `evidence` gives the scorer's (vision.votes), asked only where the rule sets
    min_agreement or min_view_deg and the rest of it holds (it looks at every match of
    the best visit); the decision carries it where it was asked."""
    order = ranking(scores)
    ratio = next_best_ratio(scores)
    best = order[0] if order and ratio is not None else None
    safe = (
        best is not None
        and frame_count >= rule.min_frames
        and ratio is not None
        and ratio < rule.max_ratio
        and scores[best] >= rule.min_best_score
    )
    e = None
    if safe and (rule.min_agreement > 0 or rule.min_view_deg > 0):
        e = evidence() if evidence is not None else None
        safe = _holds(rule, e)
    status: Status = "confident" if safe else ("unknown" if final else "not_yet")
    return Decision(
        frame_count=frame_count,
        scores=dict(scores),
        ranking=order,
        best_place=best,
        ratio=ratio,
        status=status,
        safe=safe,
        confidence=confidence_of(ratio),
        heading_deg=heading_deg,
        agreement=None if e is None else e.agreement,
        view_deg=None if e is None else e.view_deg,
        timings_ms=timings_ms or {},
    )
