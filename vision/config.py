"""Named presets for the whole pipeline, as frozen pydantic models.

`thesis` is the 2006 model exactly (DESIGN.md "The model"); `default` is our best settings,
chosen by `offload bench` (see docs/bench.md for how and on which split).
Every constant of the model is a field here, so a researcher can vary any of them.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from robotd.errors import ConfigError, field_errors

_FROZEN = ConfigDict(frozen=True, extra="forbid")


# the extraction settings a database's features may differ in (ExtractConfig.matches)
NORMALISE_KEYS = frozenset({"normalise", "dark_high_grey", "dark_mean_grey"})


class ExtractConfig(BaseModel):
    """SIFT through OpenCV (Lowe 2004: sigma 1.6, 3 layers per octave)."""

    model_config = _FROZEN
    n_features: int = Field(0, ge=0, description="keep the N strongest; 0 = all")
    n_octave_layers: int = Field(3, ge=1)
    contrast_threshold: float = Field(0.04, gt=0)
    edge_threshold: float = Field(10.0, gt=0)
    sigma: float = Field(1.6, gt=0)
    upright: bool = Field(
        False, description="zero every keypoint's angle (the camera does not roll)"
    )
    root_sift: bool = Field(False, description="RootSIFT (Hellinger) descriptors")
    max_side_px: int = Field(0, ge=0, description="downscale larger frames first; 0 = never")
    normalise: Literal["none", "stretch", "dark"] = Field(
        "none",
        description="before SIFT (whose contrast threshold is absolute), stretch the "
        "frame's 0.5th-99.5th percentile grey linearly to 0-255: never, every frame, or "
        "only a dark frame (docs/bench.md 'Light changes')",
    )
    # Two stops under a well-exposed frame; a bare wall of one mid grey is not dark (at
    # 128 / 60, 108 of ZInD's 1,152 frames, 0.5th-99.5th percentile 115-126, were
    # stretched into noise: docs/bench.md 'Light changes').
    dark_high_grey: int = Field(
        64, ge=1, le=256, description="dark: a frame whose 99.5th percentile grey is below this"
    )
    dark_mean_grey: float = Field(
        40.0, ge=0, le=256, description="dark: or whose mean grey is below this"
    )

    def matches(self, other: ExtractConfig) -> bool:
        """Whether features extracted with `other` can be stored beside and matched against
        features extracted with these settings. The normalisation is left out: it changes
        which keypoints a dark frame gives, not what a descriptor means, so a database
        extracted before it (`none`) serves and takes learns of `default`'s `dark` as it
        is (a lab's upgrade needs no reextract; `offload db reextract` makes its dark
        frames' keypoints as a new learn's)."""
        loose = set(NORMALISE_KEYS)
        return self.model_dump(exclude=loose) == other.model_dump(exclude=loose)


class MatchConfig(BaseModel):
    """Threshold matching of unit-length descriptors (thesis: Euclidean distance < 0.35)."""

    model_config = _FROZEN
    threshold: float = Field(0.35, gt=0, le=2.0)
    suppress_multiple: bool = Field(
        True, description="a database keypoint counts at most once per query frame"
    )
    method: Literal["auto", "plain", "blas"] = "auto"


class ScoreConfig(BaseModel):
    """Orientation, spread, visit and place scores (thesis equations 1-3), or votes."""

    model_config = _FROZEN
    model: Literal["thesis", "votes"] = Field(
        "thesis", description="thesis: equations 1-3; votes: vision.votes (ours)"
    )
    min_matches: int = Field(3, ge=0, description="orientation score is 0 unless m > this")
    step_deg: float = Field(10.0, gt=0)
    spread: bool = True
    visit_combine: Literal["sum", "max"] = "sum"
    use_pruned: bool = Field(False, description="match against the pruned keypoints only")


class VoteConfig(BaseModel):
    """The `votes` scoring model (vision.votes): cross-place ratio test, then every match
    votes for the rotation between the query and a stored sweep; only votes that agree
    across frames (a sequence consistent in heading) and in elevation count."""

    model_config = _FROZEN
    ratio: float = Field(0.8, gt=0, le=1.0, description="best / best-of-another-place distance")
    max_distance: float = Field(0.7, gt=0, le=2.0, description="unit-descriptor distance bound")
    offset_window_deg: float = Field(6.0, gt=0, description="votes within +- this agree")
    max_elevation_deg: float = Field(4.0, gt=0, description="|elevation change| of a match")
    hfov_deg: float = Field(48.8, gt=0, lt=180)
    search: Literal["exact", "hnsw"] = Field(
        "exact",
        description="exact: every stored keypoint (one matrix product); hnsw: the "
        "`neighbours` nearest from a faiss HNSW graph (approximate, faster)",
    )
    neighbours: int = Field(32, ge=2, description="hnsw: neighbours per query keypoint")
    hnsw_m: int = Field(16, ge=4, description="hnsw: graph degree")
    ef_search: int = Field(64, ge=8, description="hnsw: search breadth")
    geometry: Literal["rotation", "planar"] = Field(
        "rotation",
        description="rotation: matches vote for a turn only; planar: for a turn "
        "and a translation direction (vision.planar)",
    )
    visual_turns: bool = Field(
        False,
        description="place keypoints with the turns measured between neighbouring "
        "frames of a sweep, not the odometry's (vision.turns)",
    )
    refine_heading: bool = Field(
        False,
        description="planar: refine the voted turn to the one whose two-view geometry "
        "fits the most matches (vision.planar.refine_turn)",
    )
    refine_span_deg: float = Field(10.0, gt=0, le=180, description="refine within +- this")
    refine_tol_deg: float = Field(0.6, gt=0, description="refine: epipolar distance of a fit")
    refine_max_matches: int = Field(400, ge=10, description="refine on at most this many")
    refine_min_view_deg: float = Field(
        90.0, ge=0, le=360, description="refine once the matches span this much azimuth"
    )


class DecideConfig(BaseModel):
    """When a decision is safe enough for the robot to stop turning."""

    model_config = _FROZEN
    max_ratio: float = Field(0.6, gt=0, le=1.0, description="safe when next-best/best below")
    min_frames: int = Field(1, ge=1)
    min_best_score: float = Field(0.0, ge=0)
    min_agreement: float = Field(
        0.0,
        ge=0,
        le=1,
        description="votes (planar): safe only when this fraction of the best visit's "
        "matches agree on its turn and translation direction (vision.votes evidence)",
    )
    min_view_deg: float = Field(
        0.0,
        ge=0,
        le=360,
        description="votes (planar): safe only once those agreeing matches span this "
        "much of the sweep's azimuth (a look-alike seen through a doorway or an open "
        "plan fills a narrow part of the view; docs/bench.md 'Untaught places')",
    )
    view_waived_below: float = Field(
        0.0,
        ge=0,
        le=1.0,
        description="min_view_deg is not asked where the ratio is below this (0: always "
        "asked): one place far ahead of all others is trusted early, a closer race waits "
        "for the wider view (docs/bench.md 'A wide view unless far ahead')",
    )
    hold_frames: int = Field(
        1,
        ge=1,
        description="safe only once the rest of the rule has held for this many frames in "
        "a row naming the same place (a look-alike's picture seen in a frame or two: "
        "docs/bench.md 'Held for two frames')",
    )


class VisionConfig(BaseModel):
    model_config = _FROZEN
    name: str = "custom"
    extract: ExtractConfig = ExtractConfig()
    match: MatchConfig = MatchConfig()
    score: ScoreConfig = ScoreConfig()
    votes: VoteConfig = VoteConfig()
    decide: DecideConfig = DecideConfig()

    @model_validator(mode="after")
    def _evidence_needs_planar_votes(self) -> VisionConfig:
        asked = [
            f"decide.{k}" for k in ("min_agreement", "min_view_deg") if getattr(self.decide, k) > 0
        ]
        if asked and not (self.score.model == "votes" and self.votes.geometry == "planar"):
            raise ValueError(
                f"{' and '.join(asked)} needs score.model 'votes' with votes.geometry "
                "'planar' (only their matches vote for one turn and translation direction)"
            )
        return self

    @property
    def measures_turns(self) -> bool:
        """Whether headings come from turns measured between frames (vision.turns)."""
        return self.score.model == "votes" and self.votes.visual_turns

    @property
    def searches_graph(self) -> bool:
        """Whether matching searches an HNSW graph of the model's rows (vision.hnsw)."""
        return self.score.model == "votes" and self.votes.search == "hnsw"


def _thesis() -> VisionConfig:
    return VisionConfig(name="thesis")


AGREEMENT = 0.6
HOLD_FRAMES = 2
VIEW_DEG = 60.0
VIEW_WAIVED_BELOW = 0.15


def _default() -> VisionConfig:
    return VisionConfig(
        name="default",
        extract=ExtractConfig(upright=True, normalise="dark"),
        score=ScoreConfig(model="votes", use_pruned=True),
        votes=VoteConfig(geometry="planar", search="hnsw", refine_heading=True, visual_turns=True),
        decide=DecideConfig(
            max_ratio=0.3,
            min_frames=2,
            min_best_score=30.0,
            min_agreement=AGREEMENT,
            min_view_deg=VIEW_DEG,
            view_waived_below=VIEW_WAIVED_BELOW,
            hold_frames=HOLD_FRAMES,
        ),
    )


def _cautious() -> VisionConfig:
    """`default` for a robot that may be put down in rooms it was never taught: a
    decision always waits until the named visit's agreeing matches span the wider view,
    however far ahead its place is."""
    base = _default()
    return base.model_copy(
        update={
            "name": "cautious",
            "decide": base.decide.model_copy(update={"view_waived_below": 0.0}),
        }
    )


PRESETS = {"thesis": _thesis, "default": _default, "cautious": _cautious}
SECTIONS = ("extract", "match", "score", "votes", "decide")
SPEC_HELP = (
    "vision configuration: thesis, default or cautious, with settings changed after +, "
    "e.g. default+decide.max_ratio=0.2 (docs/bench.md 'Configurations')"
)


def changed_settings(spec: str) -> set[str]:
    """The `section.field` keys a configuration spec sets after its preset's name."""
    return {part.partition("=")[0].strip() for part in spec.split("+")[1:]}


def preset(spec: str) -> VisionConfig:
    """A named configuration, with settings changed after `+`: "default",
    "default+decide.max_ratio=0.2+votes.ef_search=32". The result is named `spec`."""
    name, *changes = (part.strip() for part in spec.split("+"))
    try:
        base = PRESETS[name]()
    except KeyError:
        raise ConfigError(
            f"unknown vision configuration {name!r}: expected one of {sorted(PRESETS)}"
        ) from None
    if not changes:
        return base
    data = base.model_dump()
    seen: dict[str, str] = {}
    for change in changes:
        key, eq, value = change.partition("=")
        section, dot, field = key.strip().partition(".")
        if key.strip() in seen:  # which one was meant?
            raise ConfigError(
                f"{key.strip()!r} in vision configuration {spec!r}: set twice "
                f"({seen[key.strip()]} and {value.strip()}); set it once"
            )
        seen[key.strip()] = value.strip()
        if not (eq and dot and value.strip()):
            raise ConfigError(
                f"{change!r} in vision configuration {spec!r}: expected section.field=value, "
                "e.g. decide.max_ratio=0.2"
            )
        if section not in SECTIONS:
            raise ConfigError(
                f"{key!r} in vision configuration {spec!r}: no section {section!r}, "
                f"expected one of {list(SECTIONS)}"
            )
        fields = type(getattr(base, section)).model_fields
        if field not in fields:
            raise ConfigError(
                f"{key!r} in vision configuration {spec!r}: {section} has no setting "
                f"{field!r}, expected one of {sorted(fields)}"
            )
        data[section][field] = value.strip()  # pydantic parses it as the field's type
    try:
        return VisionConfig.model_validate({**data, "name": spec})
    except ValidationError as err:
        raise ConfigError(f"vision configuration {spec!r}: {field_errors(err)}") from None
