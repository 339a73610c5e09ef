"""Localisation sweeps: the database in memory, and the state of one sweep frame by frame.

`Localiser` loads the keypoint database once (unit descriptors in one matrix, an index
where it pays); `Sweep.add_frame` extracts, matches and scores one frame and returns the
incremental decision. The scoring model is the thesis's (vision.thesis_scorer) or ours
(vision.votes), as the configuration says.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import groupby
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from robotd.errors import DatabaseError, DatasetError
from vision.alloc import release_free
from vision.config import VisionConfig, preset
from vision.database import KeypointDB
from vision.decide import Decision, decide
from vision.extract import Features, extract
from vision.hnsw import rows_for_graph
from vision.match import Pairs, to_unit_length, unit_descriptors
from vision.phase_turn import ImageSource
from vision.visits import SetRecord

if TYPE_CHECKING:
    from vision.hnsw_file import Attached
    from vision.thesis_scorer import ThesisScorer
    from vision.votes import VoteScorer


@dataclass
class Model:
    """The database as matrices: one row per keypoint, one entry per set and visit.
    Rows are ordered by (place, visit, heading), so each visit is one contiguous slice."""

    places: list[str]
    visit_names: list[tuple[str, str]]  # (place, visit) per visit index
    set_visit: np.ndarray  # visit index per set
    set_heading: np.ndarray  # stored heading per set (deg)
    set_k: np.ndarray  # keypoints per set (as matched: pruned or not)
    set_size: np.ndarray  # (width, height) per set
    kp_set: np.ndarray  # set index per keypoint row
    desc: np.ndarray  # float32 unit descriptors (M, 128)
    kp_xy: np.ndarray  # float32 (M, 2)
    visit_place: np.ndarray  # place index per visit
    visit_rows: np.ndarray  # (V, 2) first and end row of each visit
    source_rows: np.ndarray  # each row's index among all keypoints of the records
    # place -> area, for the places that belong to one (the decision's area answer)
    areas: dict[str, str] = field(default_factory=dict)
    # per-keypoint geometry the scorers derive once per model (see vision.votes), and the
    # HNSW graph (vision.hnsw): each key's value of its own type, typed where it is read
    derived: dict[object, Any] = field(default_factory=dict)

    @property
    def n_sets(self) -> int:
        return int(self.set_visit.size)


def load_model(db: KeypointDB, config: VisionConfig) -> Model:
    """Load every set of `db`, checking it was extracted as `config` extracts."""
    db.check_extracted(config)
    # the headings measured when each visit was written, where they were
    hfov = config.votes.hfov_deg if config.measures_turns else None
    return build_model(db.sets(hfov), config, db.areas())


def build_model(
    records: Sequence[SetRecord], config: VisionConfig, areas: dict[str, str] | None = None
) -> Model:
    """The model of `records`, pruned or not as `config.score.use_pruned` says, with the
    `areas` (place -> area) of its places that belong to one."""
    records = sorted(records, key=lambda r: (r.place, r.visit, r.heading_deg))
    masks = _row_masks(records, config)
    places = sorted({r.place for r in records})
    visit_names = sorted({(r.place, r.visit) for r in records})
    vindex = {v: i for i, v in enumerate(visit_names)}
    pindex = {p: i for i, p in enumerate(places)}
    descs, xys, kp_set, set_heading, set_k, set_size = [], [], [], [], [], []
    set_visit: list[int] = []
    sources = []
    base = 0
    visit_rows = np.zeros((len(visit_names), 2), np.int64)
    row = 0
    for s, (r, sel) in enumerate(zip(records, masks, strict=True)):
        d = r.descriptors[sel]
        v = vindex[(r.place, r.visit)]
        if not set_visit or set_visit[-1] != v:
            visit_rows[v, 0] = row
        row += d.shape[0]
        visit_rows[v, 1] = row
        descs.append(d)
        sources.append(base + np.nonzero(sel)[0])
        base += len(sel)
        xys.append(r.keypoints[sel, :2])
        kp_set.append(np.full(d.shape[0], s, np.int64))
        set_visit.append(v)
        set_heading.append(r.heading_deg)
        set_k.append(d.shape[0])
        set_size.append((r.width, r.height))
    desc = _unit_rows(descs, config.searches_graph)
    if config.measures_turns:
        set_heading = _measured_headings(records, config.votes.hfov_deg)
    model = Model(
        places=places,
        visit_names=visit_names,
        set_visit=np.asarray(set_visit, np.int64),
        set_heading=np.asarray(set_heading, np.float64),
        set_k=np.asarray(set_k, np.int64),
        set_size=np.asarray(set_size, np.float64).reshape(-1, 2),
        kp_set=np.concatenate(kp_set) if kp_set else np.zeros(0, np.int64),
        desc=desc,
        kp_xy=np.concatenate(xys) if xys else np.zeros((0, 2), np.float32),
        visit_place=np.asarray([pindex[p] for p, _ in visit_names], np.int64),
        visit_rows=visit_rows,
        source_rows=np.concatenate(sources) if sources else np.zeros(0, np.int64),
        areas={p: a for p, a in (areas or {}).items() if p in pindex},
    )
    return model


def _unit_rows(descs: list[np.ndarray], for_graph: bool) -> np.ndarray:
    """The sets' descriptors as one float32 array of unit rows; where the model will have
    a graph, made in memory the graph takes over (vision.hnsw.rows_for_graph)."""
    n = sum(d.shape[0] for d in descs)
    if not n:
        return np.zeros((0, descs[0].shape[1] if descs else 128), np.float32)
    if not for_graph:
        return unit_descriptors(np.concatenate(descs))
    desc = rows_for_graph(n, descs[0].shape[1])
    np.concatenate(descs, out=desc)  # uint8 (or float) rows cast as they are copied
    return to_unit_length(desc)


def _measured_headings(records: Sequence[SetRecord], hfov_deg: float) -> list[float]:
    """Each set's heading with the turns measured between neighbouring sets of its
    visit (vision.turns): as the database stored them, else measured now; `records` are in
    (place, visit, heading) order."""
    from vision.turns import CACHE

    out: list[float] = []
    for _, group in groupby(records, key=lambda r: (r.place, r.visit)):
        visit = list(group)
        stored = [r.measured_heading_deg for r in visit]
        # a NaN stored (a damaged file) would put the set's keypoints nowhere: measure again
        if all(h is not None and math.isfinite(h) for h in stored):
            out.extend(stored)  # type: ignore[arg-type]
        else:
            out.extend(CACHE.get(visit, hfov_deg).tolist())
    return out


def _row_masks(records: Sequence[SetRecord], config: VisionConfig) -> list[np.ndarray]:
    """Which keypoints of each set are matched: all, or the pruned ones; never one whose
    stored position or descriptor is NaN or infinite (a damaged file: its products would
    spoil the best match of its whole visit, its position the votes)."""
    masks = []
    for r in records:
        keep = r.keep.copy() if config.score.use_pruned else np.ones(len(r.keep), bool)
        keep &= np.isfinite(r.keypoints[:, :2]).all(axis=1)
        if r.descriptors.dtype.kind == "f":
            keep &= np.isfinite(r.descriptors).all(axis=1)
        masks.append(keep)
    return masks


def make_scorer(model: Model, config: VisionConfig) -> VoteScorer | ThesisScorer:
    if config.score.model == "votes":
        from vision.votes import VoteScorer

        return VoteScorer(model, config)
    from vision.thesis_scorer import ThesisScorer

    return ThesisScorer(model, config)


class Localiser:
    """The database loaded for localisation. Call `reload()` after the database changes."""

    def __init__(
        self, db: KeypointDB, config: VisionConfig | None = None, graph_file: Path | None = None
    ) -> None:
        """`graph_file`: where the first model's HNSW graph is read from and kept
        (vision.hnsw_file; how it went in `graph`), else it is built."""
        self.db = db
        self.config = config or preset("default")
        self.graph_file = graph_file
        self.graph: Attached | None = None
        self.reload()

    def reload(self) -> None:
        """The model loaded again, in use only once whole (on an error the last one stays).
        A reload with a graph file gives `graph` the graph's "extended" or "rebuilt",
        `saved` False: the file is not written here (the caller writes it, off the path
        that answers: offload.learn_store)."""
        old = getattr(self, "model", None)
        model = load_model(self.db, self.config)
        graph = None
        t0 = time.perf_counter()
        if model.places and self.config.votes.search == "hnsw":
            if old is not None:
                from vision.hnsw import extend

                # after a learn: the last graph with the new visit's rows, not a new one
                extended = extend(old, model, self.config.votes)
                # the same visits (areas changed, say): the same graph, the file as it was
                added = len(model.visit_names) != len(old.visit_names)
                if self.graph_file is not None and (added or not extended):
                    graph = "extended" if extended else "rebuilt"
            elif self.graph_file is not None:
                from vision.hnsw_file import attach

                self.graph = attach(self.graph_file, model, self.config.votes)
        if model.places:
            # build what the scorer derives once per model (an HNSW graph takes seconds)
            # now, not on the first frame of the next sweep
            make_scorer(model, self.config)
        if graph is not None:
            from vision.hnsw_file import Attached

            self.graph = Attached(graph, time.perf_counter() - t0, saved=False)
        elif old is not None:  # the graph as it was (the file holds it): nothing to write
            self.graph = None
        self.model = model
        release_free()  # the load's many small arrays, freed (vision.alloc)

    def start(self) -> Sweep:
        if not self.model.places:
            raise DatabaseError(f"{self.db.path} holds no places: teach some first")
        return Sweep(self.model, self.config)


@dataclass
class Sweep:
    """The state of one localisation sweep."""

    model: Model
    config: VisionConfig
    decisions: list[Decision] = field(default_factory=list)
    frame_count: int = 0

    def __post_init__(self) -> None:
        self.scorer = make_scorer(self.model, self.config)
        self._timings: dict[str, float] = {}
        self._turns = None
        if self.config.measures_turns:
            from vision.turns import SweepTurns

            self._turns = SweepTurns(self.config.votes.hfov_deg)

    def add_frame(self, image: np.ndarray, heading_deg: float) -> Decision:
        """Extract, match and score one frame taken at odometry heading `heading_deg`.
        DatasetError (a ValueError) for an image that is not one (vision.extract.to_gray)
        or a heading that is NaN or infinite."""
        _check_heading(heading_deg)
        t0 = time.perf_counter()
        feats = extract(image, self.config.extract)
        extract_ms = (time.perf_counter() - t0) * 1e3
        return self.add_features(feats, heading_deg, extract_ms, image=image)

    def add_features(
        self,
        feats: Features,
        heading_deg: float,
        extract_ms: float = 0.0,
        dots: np.ndarray | None = None,
        pairs: Pairs | None = None,
        image: ImageSource = None,
    ) -> Decision:
        """Score features already extracted; `dots` = unit query descriptors x model.desc.T,
        or the thesis model's threshold `pairs` with model.desc, when the caller found them
        (the benchmark shares them across databases and folds). `image` (the frame, or what
        loads it) lets a turn over a bare wall be measured from the whole frame.
        DatasetError (a ValueError) for a heading that is NaN or infinite."""
        _check_heading(heading_deg)
        t0 = time.perf_counter()
        if self._turns is not None:
            heading_deg = self._turns.heading(feats, float(heading_deg), image)
        turn_ms = (time.perf_counter() - t0) * 1e3
        timings = self.scorer.add(feats, heading_deg, dots, pairs)
        timings["turn"] = turn_ms
        timings["extract"] = extract_ms
        self._timings = timings
        self.frame_count += 1
        d = self._decision(final=False)
        self.decisions.append(d)
        return d

    def finish(self) -> Decision:
        """The final decision: confident, or unknown."""
        d = self._decision(final=True)
        self.decisions.append(d)
        return d

    def best_visit(self) -> int | None:
        return self.scorer.best_visit()

    @property
    def takes_products(self) -> bool:
        """Whether `add_features(dots=...)` saves work (not when an index is searched)."""
        return self.scorer.takes_products

    def _decision(self, final: bool) -> Decision:
        """The decision with its heading: refined (vision.votes) once it is confident and
        at the end (on every match: the answer the sweep ends with), when the robot acts
        on it; a frame that is not yet sure gets the quicker voted estimate."""
        t0 = time.perf_counter()
        scores = {
            p: float(s) for p, s in zip(self.model.places, self.scorer.place_scores(), strict=True)
        }
        d = decide(
            scores,
            self.frame_count,
            self.config.decide,
            final=final,
            evidence=getattr(self.scorer, "evidence", None),
            areas=self.model.areas,
            # the decision after the frame before (the final one follows the last frame's)
            previous=next(
                (p for p in reversed(self.decisions) if p.frame_count < self.frame_count), None
            ),
        )
        heading = self.scorer.heading_estimate(refine=final or d.status == "confident", fresh=final)
        timings = {**self._timings, "decide": (time.perf_counter() - t0) * 1e3}
        return d.model_copy(update={"heading_deg": heading, "timings_ms": timings})


def _check_heading(heading_deg: float) -> None:
    """DatasetError unless the frame's heading is a finite number of degrees."""
    if not math.isfinite(heading_deg):
        raise DatasetError(f"frame heading {heading_deg!r} deg: expected a finite number")
