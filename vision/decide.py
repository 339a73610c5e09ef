"""The decision after each frame: the ranking, how sure it is, and whether it is safe to stop.

A decision is `confident` once the rule of `DecideConfig` holds; until then `not_yet`; a
sweep that ends without a confident decision answers `unknown` (never a guess the robot
would act on).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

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
    timings_ms: dict[str, float] = {}


def confidence_of(ratio: float | None) -> float:
    """1 - next-best/best: 0 when two places tie, 1 when only one place scores."""
    return 0.0 if ratio is None else max(0.0, min(1.0, 1.0 - ratio))


def _agreement(agreement: Callable[[], float | None] | None) -> float:
    value = agreement() if agreement is not None else None
    return 0.0 if value is None else value


def decide(
    scores: dict[str, float],
    frame_count: int,
    rule: DecideConfig,
    final: bool = False,
    heading_deg: float | None = None,
    timings_ms: dict[str, float] | None = None,
    agreement: Callable[[], float | None] | None = None,
) -> Decision:
    """Apply the decision rule to the cumulative scores after `frame_count` frames;
    `agreement` gives the scorer's (vision.votes), asked only where the rule sets
    min_agreement and the rest of it holds (it looks at every match of the best visit)."""
    order = ranking(scores)
    ratio = next_best_ratio(scores)
    best = order[0] if order and ratio is not None else None
    safe = (
        best is not None
        and frame_count >= rule.min_frames
        and ratio is not None
        and ratio < rule.max_ratio
        and scores[best] >= rule.min_best_score
        and (rule.min_agreement <= 0 or _agreement(agreement) >= rule.min_agreement)
    )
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
        timings_ms=timings_ms or {},
    )
