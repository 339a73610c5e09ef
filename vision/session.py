"""Localisation sweeps: the database in memory, and the state of one sweep frame by frame.

`Localiser` loads the keypoint database once (unit descriptors in one matrix, an index
where it pays); `Sweep.add_frame` extracts, matches and scores one frame and returns the
incremental decision.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from robotd.errors import DatabaseError
from vision.config import VisionConfig, preset
from vision.database import KeypointDB, SetRecord
from vision.decide import Decision, decide
from vision.extract import Features, extract
from vision.heading import robust_offset, wrap180
from vision.match import FAISS_MIN_KEYPOINTS, faiss_index, match, matches_per_set, unit_descriptors
from vision.score import orientation_score, place_score, visit_score


@dataclass
class Model:
    """The database as matrices: one row per keypoint, one entry per set and visit."""

    places: list[str]
    visit_names: list[tuple[str, str]]  # (place, visit) per visit index
    set_visit: np.ndarray  # visit index per set
    set_heading: np.ndarray  # stored heading per set (deg)
    set_k: np.ndarray  # keypoints per set (as matched: pruned or not)
    kp_set: np.ndarray  # set index per keypoint row
    desc: np.ndarray  # float32 unit descriptors (M, 128)
    kp_xy: np.ndarray  # float32 (M, 2)
    visit_place: np.ndarray  # place index per visit
    index: object | None = None

    @property
    def n_sets(self) -> int:
        return int(self.set_visit.size)


def load_model(db: KeypointDB, config: VisionConfig) -> Model:
    """Load every set of `db`, checking it was extracted as `config` extracts."""
    stored = db.extract_config()
    if stored is not None and stored != config.extract:
        raise DatabaseError(
            f"{db.path} was extracted with {stored.model_dump()} but configuration "
            f"{config.name!r} extracts with {config.extract.model_dump()}: "
            "run `offload db reextract` or pick the matching configuration"
        )
    return build_model(db.sets(), config)


def build_model(records: Sequence[SetRecord], config: VisionConfig) -> Model:
    """The model of `records`, pruned or not as `config.score.use_pruned` says."""
    places = sorted({r.place for r in records})
    visit_names = sorted({(r.place, r.visit) for r in records})
    vindex = {v: i for i, v in enumerate(visit_names)}
    pindex = {p: i for i, p in enumerate(places)}
    descs, xys, kp_set, set_visit, set_heading, set_k = [], [], [], [], [], []
    for s, r in enumerate(records):
        sel = r.keep if config.score.use_pruned else np.ones(len(r.keep), bool)
        d = r.descriptors[sel]
        descs.append(d)
        xys.append(r.keypoints[sel, :2])
        kp_set.append(np.full(d.shape[0], s, np.int64))
        set_visit.append(vindex[(r.place, r.visit)])
        set_heading.append(r.heading_deg)
        set_k.append(d.shape[0])
    desc = unit_descriptors(np.concatenate(descs)) if descs else np.zeros((0, 128), np.float32)
    model = Model(
        places=places,
        visit_names=visit_names,
        set_visit=np.asarray(set_visit, np.int64),
        set_heading=np.asarray(set_heading, np.float64),
        set_k=np.asarray(set_k, np.int64),
        kp_set=np.concatenate(kp_set) if kp_set else np.zeros(0, np.int64),
        desc=desc,
        kp_xy=np.concatenate(xys) if xys else np.zeros((0, 2), np.float32),
        visit_place=np.asarray([pindex[p] for p, _ in visit_names], np.int64),
    )
    method = config.match.method
    if method == "faiss" or (method == "auto" and desc.shape[0] >= FAISS_MIN_KEYPOINTS):
        model.index = faiss_index(desc)
    return model


@dataclass
class FrameScore:
    """One query frame scored against every set."""

    orientation: np.ndarray  # per set
    visit: np.ndarray  # per visit
    place: np.ndarray  # per place
    timings_ms: dict[str, float]


def score_features(model: Model, feats: Features, config: VisionConfig) -> FrameScore:
    """Match one frame's features against the model and score every set, visit, place."""
    t0 = time.perf_counter()
    q = unit_descriptors(feats.descriptors)
    pairs = match(q, model.desc, config.match.threshold, config.match.method, model.index)
    m = matches_per_set(pairs, model.kp_set, model.n_sets, config.match.suppress_multiple)
    t1 = time.perf_counter()
    sc = config.score
    orient = np.asarray(orientation_score(m, model.set_k, sc.min_matches), dtype=np.float64)
    n_visits = len(model.visit_names)
    visit = np.zeros(n_visits)
    for v in range(n_visits):
        sel = model.set_visit == v
        visit[v] = visit_score(orient[sel], model.set_heading[sel], sc.step_deg, sc.spread)
    place = np.zeros(len(model.places))
    for p in range(len(model.places)):
        place[p] = place_score(visit[model.visit_place == p], sc.visit_combine)
    t2 = time.perf_counter()
    return FrameScore(orient, visit, place,
                      {"match": (t1 - t0) * 1e3, "score": (t2 - t1) * 1e3})


class Localiser:
    """The database loaded for localisation. Call `reload()` after the database changes."""

    def __init__(self, db: KeypointDB, config: VisionConfig | None = None) -> None:
        self.db = db
        self.config = config or preset("default")
        self.model = load_model(db, self.config)

    def reload(self) -> None:
        self.model = load_model(self.db, self.config)

    def start(self) -> Sweep:
        if not self.model.places:
            raise DatabaseError(f"{self.db.path} holds no places: teach some first")
        return Sweep(self.model, self.config)


@dataclass
class Sweep:
    """The state of one localisation sweep."""

    model: Model
    config: VisionConfig
    cumulative: np.ndarray = field(init=False)
    visit_cumulative: np.ndarray = field(init=False)
    query_headings: list[float] = field(default_factory=list)
    frames: list[FrameScore] = field(default_factory=list)
    decisions: list[Decision] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.cumulative = np.zeros(len(self.model.places))
        self.visit_cumulative = np.zeros(len(self.model.visit_names))

    def add_frame(self, image: np.ndarray, heading_deg: float) -> Decision:
        """Extract, match and score one frame taken at odometry heading `heading_deg`."""
        t0 = time.perf_counter()
        feats = extract(image, self.config.extract)
        extract_ms = (time.perf_counter() - t0) * 1e3
        return self.add_features(feats, heading_deg, extract_ms)

    def add_features(self, feats: Features, heading_deg: float, extract_ms: float = 0.0) -> Decision:
        fs = score_features(self.model, feats, self.config)
        fs.timings_ms["extract"] = extract_ms
        self.frames.append(fs)
        self.query_headings.append(float(heading_deg))
        self.cumulative += fs.place
        self.visit_cumulative += fs.visit
        d = self._decision(final=False)
        self.decisions.append(d)
        return d

    def finish(self) -> Decision:
        """The final decision: confident, or unknown."""
        d = self._decision(final=True)
        self.decisions.append(d)
        return d

    def _decision(self, final: bool) -> Decision:
        scores = {p: float(s) for p, s in zip(self.model.places, self.cumulative, strict=True)}
        timings = dict(self.frames[-1].timings_ms) if self.frames else {}
        return decide(scores, len(self.frames), self.config.decide, final=final,
                      heading_deg=self.heading_estimate(), timings_ms=timings)

    def best_visit(self) -> int | None:
        if not self.frames or self.cumulative.max() <= 0:
            return None
        best_place = int(np.argmax(self.cumulative))
        visits = np.nonzero(self.model.visit_place == best_place)[0]
        return int(visits[np.argmax(self.visit_cumulative[visits])])

    def heading_estimate(self) -> float | None:
        """Heading of the latest frame in the best visit's stored frame (degrees)."""
        v = self.best_visit()
        if v is None:
            return None
        sel = np.nonzero(self.model.set_visit == v)[0]
        offsets, weights = [], []
        for fs, hq in zip(self.frames, self.query_headings, strict=True):
            o = fs.orientation[sel]
            if o.max() > 0:
                offsets.append(wrap180(self.model.set_heading[sel][int(np.argmax(o))] - hq))
                weights.append(float(o.max()))
        off = robust_offset(offsets, weights)
        return None if off is None else float((self.query_headings[-1] + off) % 360.0)
