"""What a benchmark runs on (vision.bench): a dataset's visits extracted once for each
extraction setting and pruned as each configuration says (a Corpus), and the protocols'
folds: which visits are the database and which the queries.

Protocols:
- ``loo``  leave-one-visit-out: each visit of a place with two or more visits is a query
  against all other visits; single-visit places are distractors (the default).
- ``lopo`` leave-one-place-out: a place's visits against the other places' (untaught: the
  right answer is no confident one).
- ``kfold`` visits named alike across places (A-D): for each name V the database is every
  other visit and every place's V sweep is a query (the thesis's benchmark).
- ``robustness`` the database is the k-fold visits, the queries a later visit (E).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from robotd.errors import ConfigError, DatasetError
from vision.config import VisionConfig
from vision.dataset import VisitDir, dataset_areas, scan
from vision.extract import Features, decode, extract_all
from vision.prune import keep_masks
from vision.visits import SetRecord, visit_records

if TYPE_CHECKING:  # vision.camera imports vision.visits
    from vision.camera import FovEstimate

PROTOCOLS = ("loo", "lopo", "kfold", "robustness")
PROTOCOLS_SAID = f"{', '.join(PROTOCOLS[:-1])} or {PROTOCOLS[-1]}"


@dataclass
class Corpus:
    """Every visit of a dataset with its features, for one extraction setting."""

    visits: list[VisitDir]
    features: dict[tuple[str, str], list[Features]]
    records: dict[tuple[str, str], list[SetRecord]]
    # place -> area (dataset.json `areas`), for the places that belong to one
    areas: dict[str, str] = field(default_factory=dict)


def load_corpus(
    root: str | Path,
    config: VisionConfig,
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> Corpus:
    """Every visit of the dataset at `root`, extracted and pruned as `config` says."""
    return load_corpora(root, [config], workers, progress)[0]


def load_corpora(
    root: str | Path,
    configs: Sequence[VisionConfig],
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> list[Corpus]:
    """A Corpus for each configuration (configurations that extract and prune alike share
    one). Each frame is read once and its keypoints detected once for every extraction
    setting (vision.extract.extract_all), in `workers` threads. (Extraction is timed
    where matching is, frame by frame: `run_protocol`.)"""
    visits = scan(root, int(configs[0].score.step_deg))
    paths = [p for v in visits for _, p in v.frames]
    settings = list(dict.fromkeys(c.extract for c in configs))
    feats: list[list[Features]] = []
    with ThreadPoolExecutor(workers) as pool:
        try:
            for fs in pool.map(lambda p: extract_all(read_frame(p), settings), paths):
                feats.append(fs)
                if progress:
                    progress(len(feats), len(paths))
        except BaseException:  # a frame refused, or Ctrl-C: not after every other frame
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    corpora: dict[tuple[object, ...], Corpus] = {}
    areas = dataset_areas(root, visits)
    for c in configs:
        if _corpus_key(c) not in corpora:
            i = settings.index(c.extract)
            corpora[_corpus_key(c)] = _corpus(visits, [fs[i] for fs in feats], c, areas)
    return [corpora[_corpus_key(c)] for c in configs]


def measure_visit(visit: VisitDir, config: VisionConfig, workers: int = 2) -> FovEstimate | None:
    """The field of view one visit's frames measure, extracted, pruned and measured as
    `offload db import` stores it with the visit (vision.visits.prepare_extracted:
    vision.camera.estimate_hfov from `config`'s field of view); None where too few steps
    are measured. DatasetError naming a frame that does not decode."""
    from vision.camera import estimate_hfov

    paths = [p for _, p in visit.frames]
    with ThreadPoolExecutor(workers) as pool:
        feats = list(pool.map(lambda p: extract_all(read_frame(p), [config.extract])[0], paths))
    headings = [float(h) for h, _ in visit.frames]
    masks = keep_masks(
        [f.descriptors for f in feats], headings, config.match.threshold, config.score.step_deg
    )
    images = [partial(read_frame, path) for path in paths]
    records = visit_records(visit.place, visit.visit, headings, images, feats, masks)
    return estimate_hfov(records, config.votes.hfov_deg)


def _corpus_key(config: VisionConfig) -> tuple[object, ...]:
    """What a corpus depends on: extraction, and the pruning's threshold and step."""
    return (config.extract, config.match.threshold, config.score.step_deg)


def read_frame(path: Path) -> np.ndarray:
    """A frame decoded as `offload db import` and a worker decode it (vision.extract.decode):
    a file they refuse, such as a truncated JPEG that OpenCV's imread fills out with grey,
    is refused here too (DatasetError naming it)."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise DatasetError(f"{path}: unreadable ({err.strerror})") from err
    return decode(data, str(path))


def _corpus(
    visits: list[VisitDir], feats: list[Features], config: VisionConfig, areas: dict[str, str]
) -> Corpus:
    """The visits' features (in scan order) as stored sets, pruned as `config` says."""
    by_visit: dict[tuple[str, str], list[Features]] = {}
    frames = [(v, h) for v in visits for h, _ in v.frames]
    for (v, _), f in zip(frames, feats, strict=True):
        by_visit.setdefault((v.place, v.visit), []).append(f)
    records = {}
    for v in visits:
        fs = by_visit[(v.place, v.visit)]
        headings = [float(h) for h, _ in v.frames]
        masks = keep_masks(
            [f.descriptors for f in fs], headings, config.match.threshold, config.score.step_deg
        )
        # a set's image is read again only where a turn needs it (a bare wall)
        images = [partial(read_frame, path) for _, path in v.frames]
        records[(v.place, v.visit)] = visit_records(v.place, v.visit, headings, images, fs, masks)
    return Corpus(visits, by_visit, records, areas)


@dataclass(frozen=True)
class Fold:
    name: str
    db: list[tuple[str, str]]
    queries: list[tuple[str, str]]


def folds(visits: Sequence[VisitDir], protocol: str) -> list[Fold]:
    keys = [(v.place, v.visit) for v in visits]
    by_place: dict[str, list[str]] = {}
    for p, v in keys:
        by_place.setdefault(p, []).append(v)
    if protocol in PROTOCOLS and len(by_place) < 2:
        # one place taught: every answer names it, right whatever the robot saw (and a
        # place left out leaves nothing to answer)
        raise DatasetError(
            f"{protocol} needs two or more places: the dataset holds only "
            f"{next(iter(by_place))!r}, and with one place taught every answer names it"
        )
    if protocol == "loo":
        out = []
        for p, vs in sorted(by_place.items()):
            if len(vs) < 2:
                continue
            for v in vs:
                out.append(Fold(f"{p}/{v}", [k for k in keys if k != (p, v)], [(p, v)]))
        return out
    if protocol == "lopo":
        # every visit of a place against the others' visits: the place was never taught,
        # so the right answer is no confident one
        return [
            Fold(p, [k for k in keys if k[0] != p], [(p, v) for v in vs])
            for p, vs in sorted(by_place.items())
        ]
    names = sorted({v for _, v in keys})
    if protocol == "kfold":
        later = names[-1] if len(names) > 4 else None  # A-D fold, E is the later visit
        kf = [n for n in names if n != later]
        out = _taught(
            protocol,
            by_place,
            [
                Fold(
                    n,
                    [k for k in keys if k[1] != n and k[1] != later],
                    [k for k in keys if k[1] == n],
                )
                for n in kf
            ],
        )
        return _alike(out, later)
    if protocol == "robustness":
        if len(names) < 2:
            raise DatasetError("robustness needs a later visit beside the k-fold visits")
        later = names[-1]
        db, queries = [k for k in keys if k[1] != later], [k for k in keys if k[1] == later]
        return _taught(protocol, by_place, [Fold(later, db, queries)])
    raise ConfigError(f"unknown protocol {protocol!r}: expected {PROTOCOLS_SAID}")


def askable(
    visits: Sequence[VisitDir], protocols: Sequence[str]
) -> tuple[list[str], dict[str, str]]:
    """The `protocols` that ask a query of these visits, in their order, and those that
    would ask none, with why (`nothing_to_ask`): a run of nothing printed 0/0 rows after
    every frame was extracted. DatasetError naming why where none asks anything. Raises
    what `folds` raises for a protocol the visits cannot hold."""
    skipped = {p: why for p in protocols if (why := nothing_to_ask(visits, p)) is not None}
    if len(skipped) == len(protocols):
        said = "; ".join(f"{p} has no query to ask: {why}" for p, why in skipped.items())
        # lopo asks every place, taught once or not: what such a dataset can measure
        raise DatasetError(f"{said} (--protocol lopo asks each place as if never taught)")
    return [p for p in protocols if p not in skipped], skipped


def nothing_to_ask(visits: Sequence[VisitDir], protocol: str) -> str | None:
    """Why `protocol` would ask no query of these visits, or None where it asks one."""
    if any(f.queries for f in folds(visits, protocol)):
        return None
    if protocol == "loo":
        return (
            "every place is taught once, and leave-one-visit-out asks each visit of a "
            "place against the place's other visits: teach a place again from another spot"
        )
    return "none of its folds holds a visit"


def _alike(out: list[Fold], later: str | None) -> list[Fold]:
    """The k-fold folds, where each is a visit name several places share; else
    DatasetError naming one that is not: visits named apart (a robot names a visit by
    the time it was taught) make each fold one visit of one place, a leave-one-visit-out
    that leaves the last-named visit out of every fold as if it were the later one (E)."""
    lone = [f for f in out if len({p for p, _ in f.queries}) < 2]
    if lone:
        f = lone[0]
        also = f" (and {len(lone) - 1} more names)" if len(lone) > 1 else ""
        left = f"; {later} would be left out of every fold as the later visit" if later else ""
        raise DatasetError(
            f"kfold fold {f.name}: only {f.queries[0][0]} has a visit {f.name}{also}{left}; "
            "kfold needs every place's visits named alike (A, B, C, D; E the later one): "
            "use loo for visits named apart"
        )
    return out


def _taught(protocol: str, by_place: dict[str, list[str]], out: list[Fold]) -> list[Fold]:
    """The folds, where every query's place keeps a visit in the fold's database; else
    DatasetError: k-fold and robustness are for visits named alike across places (the
    thesis's A-D, and E the later one), and a query whose place is left without a visit
    is an untaught one (lopo's), counted wrong whatever the robot says."""
    for f in out:
        taught = {p for p, _ in f.db}
        bare = sorted({p for p, _ in f.queries if p not in taught})
        if bare:
            shown = ", ".join(f"{p} ({', '.join(sorted(by_place[p]))})" for p in bare[:3])
            more = f" and {len(bare) - 3} more" if len(bare) > 3 else ""
            raise DatasetError(
                f"{protocol} fold {f.name}: {shown}{more} would have no visit left in the "
                f"database; {protocol} needs every place's visits named alike (A, B, C, D; "
                "E the later one): use loo for places with uneven visits"
            )
    return out
