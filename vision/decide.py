"""The decision after each frame: the ranking, how sure it is, and whether it is safe to stop.

A decision is `confident` once the rule of `DecideConfig` holds; until then `not_yet`; a
sweep that ends without a confident decision answers `unknown` (never a guess the robot
would act on). A database of one place tells nothing with confidence: a ratio needs a
runner-up.

Where the best place belongs to an area (places of one open-plan space, declared with
`offload db area`), the same rule is also applied to the area: its ratio is the best place
outside the area over the best place. `area_safe` says the robot is sure of the area even
where the places in it split the votes and it is not sure which of them.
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
    # the best place's area, where it belongs to one, and whether the rule holds for it
    area: str | None = None
    area_ratio: float | None = None
    area_safe: bool = False
    timings_ms: dict[str, float] = {}
    # frames in a row (this one last) the rule has held for this best place, and for its
    # area: what `DecideConfig.hold_frames` asks of (not on the wire)
    held_frames: int = 0
    area_held_frames: int = 0


def confidence_of(ratio: float | None) -> float:
    """1 - next-best/best: 0 when two places tie, 1 when only one place scores."""
    return 0.0 if ratio is None else max(0.0, min(1.0, 1.0 - ratio))


class Evidence(NamedTuple):
    """How the best visit's matches (every frame so far) support it (vision.votes):
    the fraction that agree on its turn and translation direction, and how wide a view
    (degrees of the sweep's azimuth) those agreeing matches span."""

    agreement: float
    view_deg: float


def _holds(rule: DecideConfig, e: Evidence | None, ratio: float) -> bool:
    view = rule.min_view_deg if ratio >= rule.view_waived_below else 0.0
    return e is not None and e.agreement >= rule.min_agreement and e.view_deg >= view


def decide(
    scores: dict[str, float],
    frame_count: int,
    rule: DecideConfig,
    final: bool = False,
    heading_deg: float | None = None,
    timings_ms: dict[str, float] | None = None,
    evidence: Callable[[], Evidence | None] | None = None,
    areas: dict[str, str] | None = None,
    previous: Decision | None = None,
) -> Decision:
    """Apply the decision rule to the cumulative scores after `frame_count` frames;
    `evidence` gives the scorer's (vision.votes), asked only where the rule sets
    min_agreement or min_view_deg and the rest of it holds (it looks at every match of
    the best visit); the decision carries it where it was asked. `areas` (place -> area)
    gives the area answer. `previous` is the decision after the frame before, for
    `hold_frames`."""
    order = ranking(scores)
    ratio = next_best_ratio(scores)
    best = order[0] if order and ratio is not None else None
    area = (areas or {}).get(best) if best is not None else None
    area_ratio = None
    if area is not None and best is not None and scores[best] > 0:
        outside = [s for p, s in scores.items() if (areas or {}).get(p) != area]
        area_ratio = max(outside, default=0.0) / scores[best]
    asks = rule.min_agreement > 0 or rule.min_view_deg > 0
    asked: list[Evidence | None] = []  # the evidence, once it was asked for

    def holds(r: float | None, rival: bool) -> bool:
        ok = (
            rival
            and best is not None
            and frame_count >= rule.min_frames
            and r is not None
            and r < rule.max_ratio
            and scores[best] >= rule.min_best_score
        )
        if ok and asks:
            assert r is not None  # ok says so
            if not asked:
                asked.append(evidence() if evidence is not None else None)
            ok = _holds(rule, asked[0], r)
        return ok

    # A ratio needs a runner-up. Against a single place (or an area holding every place)
    # next-best/best is 0 whatever the robot sees, and the cross-place ratio test of the
    # matches has no other place either: shown another demo room, a sweep against one room
    # taught alone was told it with confidence 63 times in 90 (docs/bench.md 'One place
    # taught'). So nothing is told with confidence there; the best guess stays.
    place_holds = holds(ratio, len(scores) > 1)
    beyond = any((areas or {}).get(p) != area for p in scores)
    area_holds = area is not None and (place_holds or holds(area_ratio, beyond))
    p = previous
    held = _streak(place_holds, best, p.best_place if p else None, p.held_frames if p else 0)
    area_held = _streak(area_holds, area, p.area if p else None, p.area_held_frames if p else 0)
    safe = place_holds and held >= rule.hold_frames
    area_safe = area is not None and (safe or (area_holds and area_held >= rule.hold_frames))
    e = asked[0] if asked else None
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
        area=area,
        area_ratio=area_ratio,
        area_safe=area_safe,
        timings_ms=timings_ms or {},
        held_frames=held,
        area_held_frames=area_held,
    )


def _streak(holds_now: bool, name: str | None, before: str | None, held_before: int) -> int:
    """Frames in a row the rule has held for `name`, this one last."""
    if not holds_now:
        return 0
    return held_before + 1 if name is not None and name == before else 1
