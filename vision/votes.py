"""Our scoring model: matches that survive a cross-place ratio test vote for the rotation
between the query sweep and a stored sweep; only votes that agree count.

Why: on real rooms seen metres apart, the thesis's m/k scores reward sets with few
keypoints and any place with many visits. Here, for every query keypoint and every stored
visit, the nearest keypoint of that visit is a candidate match if it is clearly nearer than
the nearest keypoint of any *other place* (Lowe's ratio test, but the same feature seen in
the adjoining stored heading or another visit of the same place is not ambiguity). Each
candidate gives the bearing of the feature in both sweeps; their difference is the turn
between the sweeps. A robot turning on the spot keeps that turn constant over its frames
(the thesis's unbuilt "orientation sequence factor") and keeps a feature's elevation
(geometric check), so a visit's score is the largest number of matches, over all frames so
far, whose turns agree within a window and whose elevation barely changed. The place score
is its best visit's (summing visits favours places taught more often). The heading estimate
is that agreed turn, refined as the mean of its votes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Literal, cast, overload

import numpy as np

from vision.config import VisionConfig
from vision.decide import Evidence
from vision.extract import Features
from vision.heading import wrap180
from vision.hnsw import row_index
from vision.match import unit_descriptors
from vision.visit_matches import VisitMatches

if TYPE_CHECKING:
    from vision.planar import PlanarAccumulator
    from vision.session import Model

# per (query, visit) pair accepted, the stored keypoint row it matched
BestRow = Callable[[np.ndarray, np.ndarray], np.ndarray]

BINS = 360  # one-degree offset bins
REFINE_GROWTH = 1.25  # the heading is refined again once a visit's matches grew this much
REVOTED_DEG = 2.0  # ... or once its voted turn moved by more than a turn bin
# other vote peaks with this share of the best's votes are refined too, at most RIVAL_MOST
# of them (vision.planar.refine_among)
RIVAL_SHARE = 0.25
RIVAL_MOST = 2


def bearings(
    xy: np.ndarray, heading_deg: np.ndarray, size: np.ndarray, hfov_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    """World bearing (deg, CCW) and elevation (deg) of image points of a level camera at
    `heading_deg`; `size` (N, 2) = width, height of each point's image."""
    w, h = size[:, 0], size[:, 1]
    f = (w / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    dx = xy[:, 0] - w / 2.0
    dy = xy[:, 1] - h / 2.0
    az = heading_deg - np.degrees(np.arctan2(dx, f))
    el = np.degrees(np.arctan2(-dy, np.hypot(f, dx)))
    return az, el


# rows of stored keypoints whose rays or bearings are computed at a time
STORED_ROWS = 65536


@overload
def _stored(model: Model, kind: Literal["rays"], hfov_deg: float) -> np.ndarray: ...
@overload
def _stored(
    model: Model, kind: Literal["bearings"], hfov_deg: float
) -> tuple[np.ndarray, np.ndarray]: ...
def _stored(model: Model, kind: str, hfov_deg: float) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """The database keypoints' bearings or rays, computed once per model (every sweep
    against the same database shares them)."""
    key = (kind, hfov_deg)
    if key not in model.derived:
        from vision.planar import rays

        n = model.kp_set.size
        out = np.empty((n, 3)) if kind == "rays" else np.empty((2, n))
        # a block of rows at a time: the float64 temporaries of all of them at once were
        # most of a start's peak (170 MB at 685,616 rows)
        for a in range(0, n, STORED_ROWS):
            b = min(n, a + STORED_ROWS)
            args = (
                model.kp_xy[a:b].astype(np.float64),
                model.set_heading[model.kp_set[a:b]],
                model.set_size[model.kp_set[a:b]],
                hfov_deg,
            )
            if kind == "rays":
                out[a:b] = rays(*args)
            else:
                out[:, a:b] = bearings(*args)
        model.derived[key] = out if kind == "rays" else (out[0], out[1])
    stored: np.ndarray | tuple[np.ndarray, np.ndarray] = model.derived[key]
    return stored


def _row_visit(model: Model) -> np.ndarray:
    if "row_visit" not in model.derived:
        model.derived["row_visit"] = model.set_visit[model.kp_set]
    row_visit: np.ndarray = model.derived["row_visit"]
    return row_visit


def _azimuth_span_deg(rays: np.ndarray) -> float:
    """How wide (deg) the rays' azimuths are spread: 360 less the widest gap."""
    if rays.shape[0] < 2:
        return 0.0
    az = np.sort(np.degrees(np.arctan2(rays[:, 1], rays[:, 0])) % 360.0)
    gaps = np.diff(np.r_[az, az[0] + 360.0])
    return float(360.0 - gaps.max())


class VoteScorer:
    def __init__(self, model: Model, config: VisionConfig) -> None:
        self.model = model
        self.cfg = config.votes
        n_v = len(model.visit_names)
        self.hist = np.zeros((n_v, BINS))
        self.offset_sum = np.zeros((n_v, BINS, 2))  # sin/cos sums for the refined mean
        self.last_heading = 0.0
        # visits are ordered by place: the first visit column of every place
        vp = model.visit_place
        self.place_first_visit = np.nonzero(np.r_[True, vp[1:] != vp[:-1]])[0] if vp.size else vp
        self.window = round(self.cfg.offset_window_deg)
        self.planar: PlanarAccumulator | None = None
        if self.cfg.geometry == "planar":
            from vision.planar import PlanarAccumulator

            self.planar = PlanarAccumulator(n_v, theta_window=0, phi_window=1)
            self.rays_s = _stored(model, "rays", self.cfg.hfov_deg)
            # every frame's matches per visit, in frame order (query rays, stored rays): the
            # heading is refined on the best visit's (vision.planar.refine_among: the voted
            # turn and its rivals). Per visit, so a frame's look costs what the visit holds,
            # not every match of the sweep so far.
            self.matches = VisitMatches()
            # visit: (matches, refined turn, the voted turn it was refined from)
            self._refined: dict[int, tuple[int, float, float]] = {}
            # visit: (theta bin, phi bin, which of its matches agree with that cell)
            self._agreeing: dict[int, tuple[int, int, np.ndarray]] = {}
        else:
            self.az_s, self.el_s = _stored(model, "bearings", self.cfg.hfov_deg)
        self.index = row_index(model, self.cfg) if self.cfg.search == "hnsw" else None

    @property
    def takes_products(self) -> bool:
        """Whether `add` uses precomputed products (an index searches without them)."""
        return self.index is None

    def _exact_best(
        self, q: np.ndarray, dots: np.ndarray | None
    ) -> tuple[np.ndarray, BestRow, np.ndarray | None]:
        """Every query keypoint's best product with each visit, from the full product; a
        function giving the best stored keypoint of (query, visit) pairs; no floor (see
        `_knn_best`)."""
        m = self.model
        if dots is None:
            dots = q @ m.desc.T
        n, n_v = dots.shape[0], len(m.visit_names)
        # one reduceat, as build_model lays the visits' rows out one after another (a
        # visit without rows keeps -1)
        vbest = np.full((n, n_v), -1.0, np.float32)
        nonempty = np.nonzero(m.visit_rows[:, 1] > m.visit_rows[:, 0])[0]
        if nonempty.size:
            vbest[:, nonempty] = np.maximum.reduceat(dots, m.visit_rows[nonempty, 0], axis=1)

        def best_j(qi: np.ndarray, vi: np.ndarray) -> np.ndarray:
            # which stored keypoint is the best: only for the accepted (query, visit) pairs
            j = np.zeros(qi.size, np.int64)
            for v in np.unique(vi):
                sel = np.nonzero(vi == v)[0]
                a, b = m.visit_rows[v]
                j[sel] = a + np.argmax(dots[qi[sel], a:b], axis=1)
            return j

        return vbest, best_j, None

    def _knn_best(self, q: np.ndarray) -> tuple[np.ndarray, BestRow, np.ndarray | None]:
        """The same from each query keypoint's k nearest stored keypoints (faiss HNSW):
        visits without a neighbour keep -1, so they cannot match. The floor is the k-th
        product: beyond the k neighbours every product is at most that, so as the best of
        another place it can only make the ratio test stricter."""
        m, k = self.model, self.cfg.neighbours
        assert self.index is not None  # add calls this only with an index
        sims, ids = self.index.search(q, k, self.cfg.ef_search)
        n, n_v = q.shape[0], len(m.visit_names)
        valid = ids >= 0
        qi = np.repeat(np.arange(n), k)[valid.ravel()]
        rows = self.index.rows[ids[valid]]
        vi = _row_visit(m)[rows]
        # neighbours come best first: the first of each (query, visit) is its best
        key = qi * n_v + vi
        _, first = np.unique(key, return_index=True)
        vbest = np.full((n, n_v), -1.0, np.float32)
        jbest = np.zeros((n, n_v), np.int64)
        vbest[qi[first], vi[first]] = sims[valid][first]
        jbest[qi[first], vi[first]] = rows[first]
        floor = np.where(valid[:, -1], sims[:, -1], -1.0).astype(np.float32)
        return vbest, lambda a, b: jbest[a, b], floor

    def add(
        self,
        feats: Features,
        heading_deg: float,
        dots: np.ndarray | None = None,
        pairs: object | None = None,
    ) -> dict[str, float]:
        """Score one frame; `dots` (query x database products) may be given precomputed
        (ignored when searching an index, see `takes_products`)."""
        if pairs is not None:
            raise ValueError("the votes model takes nearest neighbours, not threshold pairs")
        t0 = time.perf_counter()
        self.last_heading = heading_deg
        m, cfg = self.model, self.cfg
        if len(feats) == 0 or m.desc.shape[0] == 0:
            return {"match": 0.0, "score": 0.0}
        q = unit_descriptors(feats.descriptors)
        if self.index is not None:
            vbest, best_j, floor = self._knn_best(q)
        else:
            vbest, best_j, floor = self._exact_best(q, dots)
        t1 = time.perf_counter()
        n = q.shape[0]
        pbest = np.maximum.reduceat(vbest, self.place_first_visit, axis=1)  # (n, P)
        if pbest.shape[1] > 1:
            top2 = np.partition(pbest, pbest.shape[1] - 2, axis=1)[:, -2:]
            second, first = top2[:, 0], top2[:, 1]
        else:
            first = pbest[:, 0]
            second = np.full(n, -1.0, np.float32)
        p_of_v = m.visit_place
        # best of another place: the first unless this place holds it
        other = np.where(pbest[:, p_of_v] >= first[:, None], second[:, None], first[:, None])
        if floor is not None:
            other = np.maximum(other, floor[:, None])
        d = np.sqrt(np.maximum(0.0, 2.0 - 2.0 * vbest))
        d_other = np.sqrt(np.maximum(0.0, 2.0 - 2.0 * other))
        ok = (d < cfg.max_distance) & (d < cfg.ratio * d_other)
        qi, vi = np.nonzero(ok)
        if qi.size:
            j = best_j(qi, vi)
            # a stored keypoint counts once per frame: keep its closest query keypoint
            order = np.lexsort((d[qi, vi], j))
            first_of_j = np.r_[True, j[order][1:] != j[order][:-1]]
            keep = order[first_of_j]
            qi, vi, j = qi[keep], vi[keep], j[keep]
            size = np.array([[feats.width, feats.height]], np.float64).repeat(qi.size, 0)
            if self.planar is not None:
                self._add_planar(feats, heading_deg, qi, vi, j, size)
                t2 = time.perf_counter()
                return {"match": (t1 - t0) * 1e3, "score": (t2 - t1) * 1e3}
            az_q, el_q = bearings(
                feats.keypoints[qi, :2].astype(np.float64),
                np.full(qi.size, heading_deg),
                size,
                cfg.hfov_deg,
            )
            good = np.abs(el_q - self.el_s[j]) < cfg.max_elevation_deg
            off = np.mod(self.az_s[j][good] - az_q[good], 360.0)
            bins = np.rint(off).astype(np.int64) % BINS
            np.add.at(self.hist, (vi[good], bins), 1.0)
            rad = np.radians(off)
            np.add.at(self.offset_sum, (vi[good], bins, 0), np.sin(rad))
            np.add.at(self.offset_sum, (vi[good], bins, 1), np.cos(rad))
        t2 = time.perf_counter()
        return {"match": (t1 - t0) * 1e3, "score": (t2 - t1) * 1e3}

    def _add_planar(
        self,
        feats: Features,
        heading_deg: float,
        qi: np.ndarray,
        vi: np.ndarray,
        j: np.ndarray,
        size: np.ndarray,
    ) -> None:
        from vision.planar import rays, votes

        b_q = rays(
            feats.keypoints[qi, :2].astype(np.float64),
            np.full(qi.size, heading_deg),
            size,
            self.cfg.hfov_deg,
        )
        b_s = self.rays_s[j]
        tb, pb, mi = votes(b_q, b_s, self.cfg.offset_window_deg)
        assert self.planar is not None  # add calls this only for the planar geometry
        self.planar.add(vi[mi], tb, pb, np.ones(mi.size, np.float32))
        self.matches.add(vi, b_q, b_s)

    def _refined_turn(self, v: int, fresh: bool = False) -> float:
        """The turn to visit `v`: the voted one refined on the visit's matches. Refined
        again only once the visit's matches have grown by REFINE_GROWTH since (a few more
        matches move it by hundredths of a degree; a confident sweep that goes on turning
        would pay ~3 ms a frame), once the voted turn moved by more than REVOTED_DEG, or
        when `fresh` (the sweep's final answer: frames after the circle closed carry the
        headings corrected by it)."""
        n = self.matches.count(v)
        last = self._refined.get(v)
        assert self.planar is not None  # only the planar geometry refines
        voted = self.planar.best_theta_deg(v)
        # the votes can move to another turn before the matches grow (ZInD's room 06
        # pano_11: 151 -> 57 deg in one frame), and a refinement of the old one is no
        # answer for the new
        moved = last is not None and abs(wrap180(voted - last[2])) > REVOTED_DEG
        if fresh or last is None or moved or n >= REFINE_GROWTH * last[0]:
            from vision.planar import refine_among

            b_q, b_s = self.matches.of(v)
            # evenly spread over the sweep: the cost stays bounded as frames add matches
            every = -(-b_q.shape[0] // self.cfg.refine_max_matches)
            b_q, b_s = b_q[::every], b_s[::every]
            refined = None
            # over a narrower view (a sweep's first frames) a turn and a sideways
            # translation fit about equally well: the votes' turn is steadier there
            if _azimuth_span_deg(b_q) >= self.cfg.refine_min_view_deg:
                apart = 2.0 * self.cfg.refine_span_deg  # rivals' searches do not overlap
                rivals = self.planar.rival_turns_deg(v, RIVAL_SHARE, apart, RIVAL_MOST)
                refined = refine_among(
                    b_q, b_s, [voted, *rivals], self.cfg.refine_span_deg, self.cfg.refine_tol_deg
                )
            self._refined[v] = (max(n, 1), voted if refined is None else refined, voted)
        return self._refined[v][1]

    def _windowed(self) -> np.ndarray:
        """Votes within +- window of every offset bin (circular), per visit."""
        w = self.window
        padded = np.concatenate([self.hist[:, -w:], self.hist, self.hist[:, :w]], axis=1)
        c = np.cumsum(np.concatenate([np.zeros((self.hist.shape[0], 1)), padded], axis=1), axis=1)
        return c[:, 2 * w + 1 :] - c[:, : -2 * w - 1]

    def visit_scores(self) -> np.ndarray:
        if not self.hist.size:
            return np.zeros(0)
        if self.planar is not None:
            return self.planar.visit_scores()
        return cast(np.ndarray, self._windowed().max(axis=1))

    def place_scores(self) -> np.ndarray:
        vs = self.visit_scores()
        if not vs.size:
            return np.zeros(len(self.model.places))
        return np.maximum.reduceat(vs, self.place_first_visit)

    def best_visit(self) -> int | None:
        vs = self.visit_scores()
        if not vs.size or vs.max() <= 0:
            return None
        best_place = int(np.argmax(self.place_scores()))
        visits = np.nonzero(self.model.visit_place == best_place)[0]
        return int(visits[np.argmax(vs[visits])])

    def evidence(self) -> Evidence | None:
        """How the best visit's matches (every frame so far) support it: the fraction that
        vote in its best cell, the turn and translation direction it scores (near 1 where
        the place is seen again, a fraction where matches to an untaught look-alike agree
        by chance), and the azimuth those agreeing matches span (planar geometry only;
        None before any match)."""
        v = self.best_visit()
        if self.planar is None or v is None:
            return None
        from vision.planar import agreeing

        b_q, b_s = self.matches.of(v)
        if not b_q.shape[0]:
            return None
        t, p = self.planar.peak(v)
        # Whether a match agrees depends on it and the cell alone: while the visit's peak
        # stays in its cell, only the matches since the last look are new to test.
        seen = self._agreeing.get(v)
        done = seen[2] if seen is not None and seen[:2] == (t, p) else np.zeros(0, bool)
        new = agreeing(
            b_q[done.size :], b_s[done.size :], t, p, self.cfg.offset_window_deg, self.planar.pw
        )
        ok = np.concatenate([done, new])
        self._agreeing[v] = (t, p, ok)
        return Evidence(float(ok.mean()), _azimuth_span_deg(b_q[ok]))

    def heading_estimate(self, refine: bool = True, fresh: bool = False) -> float | None:
        """The latest frame's heading in the best visit's stored frame (degrees); with
        `refine` and `refine_heading`, on the exact two-view geometry (vision.planar), on
        every match so far when `fresh`."""
        v = self.best_visit()
        if v is None:
            return None
        if self.planar is not None:
            refined = refine and self.cfg.refine_heading
            turn = self._refined_turn(v, fresh) if refined else self.planar.best_theta_deg(v)
            return float((self.last_heading + turn) % 360.0)
        centre = int(np.argmax(self._windowed()[v]))
        idx = np.arange(centre - self.window, centre + self.window + 1) % BINS
        s, c = self.offset_sum[v, idx, 0].sum(), self.offset_sum[v, idx, 1].sum()
        offset = math.degrees(math.atan2(s, c))
        return float((self.last_heading + offset) % 360.0)
