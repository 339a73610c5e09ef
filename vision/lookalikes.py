"""Which taught places look alike: every stored visit localised against the rest of the
database, as a worker would localise a robot put down where that visit was taught.

Why: a robot is told a place with confidence where a taught place's matches agree on
one geometry, and in an open plan, through a doorway or in a room furnished like another,
a neighbour's do (docs/bench.md "Untaught places"). The benchmark measures that on a
dataset; a lab wants it for the places it taught, before its robot acts on an answer. Each
visit is asked twice: with its place's other visits in the database (the robot put down
again where it was taught: told another place, that is a mistake it would make), and with
its whole place left out (the robot put down in that place away from where it was taught,
or in a room never taught: told another place, the two look alike from there). Places
that look alike are one area (`offload db area`), or each needs a visit taught from where
the robot will be put down.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from itertools import groupby

from robotd.errors import DatabaseError
from vision.config import VisionConfig
from vision.database import KeypointDB
from vision.extract import Features
from vision.hnsw import share
from vision.phase_turn import ImageSource
from vision.session import Model, Sweep, build_model
from vision.visits import SetRecord

Frame = tuple[Features, float, ImageSource]


@dataclass(frozen=True)
class Told:
    """What one sweep was told."""

    answer: str | None  # the final best place
    ratio: float | None  # its final next-best/best
    confident: str | None  # the place it was first told with confidence
    frame: int | None  # after how many frames


@dataclass(frozen=True)
class VisitCheck:
    """One stored visit's sweep localised against the rest of the database: with its
    place's other visits (`taught`; None for a place taught once) and without (`untaught`:
    every other place's visits)."""

    place: str
    visit: str
    taught: Told | None
    untaught: Told

    @property
    def mistaken(self) -> bool:
        """Told another place with confidence though its own was taught."""
        t = self.taught
        return t is not None and t.confident is not None and t.confident != self.place

    @property
    def lookalike(self) -> str | None:
        """The place it was told with confidence where its own was not taught."""
        return self.untaught.confident


@dataclass(frozen=True)
class Lookalike:
    """Two places: visits of one told the other with confidence, where their own place was
    left out (`visits`) or even where it was taught (`mistaken`)."""

    places: tuple[str, str]  # sorted
    visits: tuple[str, ...]  # "place/visit" told the other, its own left out
    mistaken: tuple[str, ...]  # those told the other even with their own place taught
    same_area: bool  # already one area: the robot is sure of the area there


def check_visits(
    db: KeypointDB,
    config: VisionConfig,
    progress: Callable[[int, int], None] | None = None,
    places: Sequence[str] | None = None,
) -> list[VisitCheck]:
    """Every visit of `db` (of `places` only, where given) as a query against the
    others, with and without its place's other visits, read at the field of view `config`
    sets (vision.camera.worker_config gives a worker's). One search graph of the whole
    database serves every check (vision.hnsw.share), searched without what it leaves out."""
    db.check_extracted(config)
    # from the catalogue, before every set's keypoints are read
    per_place = Counter(place for place, _ in db.visits())
    unknown = sorted(set(places or ()) - set(per_place))
    if unknown:
        raise DatabaseError(f"no place {', '.join(map(repr, unknown))} in {db.path}")
    if len(per_place) < 2:
        return []  # nothing to tell a place from
    hfov = config.votes.hfov_deg if config.measures_turns else None
    records = db.sets(hfov)
    areas = db.areas()
    visits = [
        (key, list(group)) for key, group in groupby(records, key=lambda r: (r.place, r.visit))
    ]
    if places:
        visits = [v for v in visits if v[0][0] in places]
    # one search graph, of every visit, searched without those each check leaves out
    full = build_model(records, config, areas) if config.searches_graph else None

    def model_of(kept: list[SetRecord]) -> Model:
        model = build_model(kept, config, areas)
        if full is not None:
            share(full, model, config.votes)
        return model

    out = []
    # visits come in place order: one model without the place for all of its visits
    for place, group in groupby(visits, key=lambda kv: kv[0][0]):
        without = model_of([r for r in records if r.place != place])
        for (_, visit), sets in group:
            taught = None
            if per_place[place] > 1:
                rest = model_of([r for r in records if (r.place, r.visit) != (place, visit)])
                taught = told(rest, config, _frames(sets))
            out.append(VisitCheck(place, visit, taught, told(without, config, _frames(sets))))
            if progress:
                progress(len(out), len(visits))
    return out


def told(model: Model, config: VisionConfig, frames: Iterable[Frame]) -> Told:
    """What a sweep of `frames` (features, odometry heading, the image or what loads it)
    is told against `model`, frame by frame as a worker answers them."""
    sweep = Sweep(model, config)
    first = None
    for feats, heading, image in frames:
        d = sweep.add_features(feats, heading, image=image)
        if first is None and d.status == "confident":
            first = d
    final = sweep.finish()
    return Told(
        final.best_place,
        final.ratio,
        None if first is None else first.best_place,
        None if first is None else first.frame_count,
    )


def _frames(sets: list[SetRecord]) -> Iterator[Frame]:
    for r in sets:
        yield Features(r.keypoints, r.descriptors, r.width, r.height), r.heading_deg, r.image


def lookalikes(checks: list[VisitCheck], areas: dict[str, str]) -> list[Lookalike]:
    """The pairs of places the checks found alike (or confused), those with mistakes
    first, then those with most visits."""

    def pair(c: VisitCheck, other: str) -> tuple[str, str]:
        return (c.place, other) if c.place < other else (other, c.place)

    alike: dict[tuple[str, str], list[str]] = {}
    wrong: dict[tuple[str, str], list[str]] = {}
    for c in checks:
        if c.lookalike is not None:
            alike.setdefault(pair(c, c.lookalike), []).append(f"{c.place}/{c.visit}")
        if c.mistaken:
            wrong.setdefault(pair(c, c.taught.confident), []).append(f"{c.place}/{c.visit}")  # type: ignore[union-attr,arg-type]
    pairs = [
        Lookalike(
            p,
            tuple(alike.get(p, ())),
            tuple(wrong.get(p, ())),
            p[0] in areas and areas.get(p[0]) == areas.get(p[1]),
        )
        for p in {**alike, **wrong}
    ]
    return sorted(pairs, key=lambda x: (-len(x.mistaken), -len(x.visits), x.places))
