"""Planar two-view geometry votes for the `votes` model (geometry = "planar").

A robot's camera moves in a horizontal plane at a fixed height: between a stored sweep
and the query sweep there is one turn theta about the vertical and one horizontal
translation direction phi. A match (query bearing b_q, stored bearing b_s, both 3-D unit
rays in their sweep's frame) is consistent with (theta, phi) when b_s, t and
u = Rz(theta) b_q are coplanar (the epipolar constraint) and both rays see the point in
front (positive depths). For every theta bin a match with enough elevation fixes phi; it
votes there. Matches that agree with a pure turn (small translation, far features) vote
for every phi at that theta. A visit's score is the largest windowed vote count.
"""

from __future__ import annotations

import math
from typing import cast

import cv2
import numpy as np

THETA_BINS = 180  # 2 degrees
PHI_BINS = 36  # 10 degrees
_THETA = np.radians(np.arange(THETA_BINS) * (360.0 / THETA_BINS))
_COS_THETA, _SIN_THETA = np.cos(_THETA).astype(np.float32), np.sin(_THETA).astype(np.float32)


def rays(xy: np.ndarray, heading_deg: np.ndarray, size: np.ndarray, hfov_deg: float) -> np.ndarray:
    """Unit 3-D rays (N, 3) in the sweep frame (x at heading 0, y left, z up)."""
    w, h = size[:, 0], size[:, 1]
    f = (w / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    fwd, left, up = np.ones_like(w), -(xy[:, 0] - w / 2.0) / f, -(xy[:, 1] - h / 2.0) / f
    c, s = np.cos(np.radians(heading_deg)), np.sin(np.radians(heading_deg))
    r = np.stack([c * fwd - s * left, s * fwd + c * left, up], axis=1)
    return cast(np.ndarray, r / np.linalg.norm(r, axis=1, keepdims=True))


def _epipolar(
    ux: np.ndarray, uy: np.ndarray, uz: np.ndarray, sx: np.ndarray, sy: np.ndarray, sz: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per match and turn (arrays that broadcast): the horizontal part (nx, ny) of the
    normal n = u x b_s of the epipolar plane through the turned query ray u and the stored
    ray b_s, and det = ux sy - sx uy. The horizontal translation direction t in the plane
    is orthogonal to n: t = +-(-ny, nx) / |n_xy|, phi = atan2(nx, -ny) or the opposite."""
    return uy * sz - uz * sy, uz * sx - ux * sz, ux * sy - sx * uy


def _front_flip(uz: np.ndarray, sz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where a match can be seen in front of both cameras, and where its t is the
    opposite of (-ny, nx): neither depends on the turn.

    The depths come from the horizontal components, lam_s b_s - lam_q u = t, so with
    t = (-ny, nx) / |n_xy|: lam_s det = (ux nx + uy ny) / |n_xy| = -uz det / |n_xy| and
    lam_q det = (sx nx + sy ny) / |n_xy| = -sz det / |n_xy| (expand n). Both depths share
    a sign where uz sz > 0 (a point above, or below, the horizon in both views), and they
    are negative, so t is the opposite direction, where uz > 0. (Computed from the turned
    rays these were eight array operations per match and turn; the votes' hottest path.)"""
    return uz * sz > 0, uz > 0


def _phi(nx: np.ndarray, ny: np.ndarray, flip: np.ndarray) -> np.ndarray:
    """The translation direction (radians) of `_epipolar`'s t."""
    return cast(np.ndarray, np.arctan2(nx, -ny) + np.where(flip, math.pi, 0.0))


# OpenCV's phase is good to about 0.3 deg (its documentation): a bin it puts within this
# many bins (0.5 deg) of an edge is taken from np.arctan2 (see _phi_bins)
_PHI_EXACT_BINS = 0.5 * PHI_BINS / 360.0


def _phi_bins(nx: np.ndarray, ny: np.ndarray, flip: np.ndarray) -> np.ndarray:
    """The PHI_BINS bin of `_phi`'s direction: floor(mod(phi, 2 pi) / 2 pi * PHI_BINS),
    the bin np.arctan2 gives. Why not arctan2 alone: on the votes' tens of thousands of
    (match, turn) pairs a frame it was their costliest step, and cv2.phase is some 50x
    faster; only the few pairs near a bin's edge need it exact."""
    if nx.size == 0:
        return np.zeros(0, np.int64)
    fast = cast(np.ndarray, cv2.phase(-ny, nx)).reshape(-1)  # atan2(nx, -ny), in [0, 2 pi]
    x = (fast + flip * np.float32(math.pi)) * np.float32(PHI_BINS / (2 * math.pi))
    out: np.ndarray = x.astype(np.int64)  # x >= 0: the floor
    out[out >= PHI_BINS] -= PHI_BINS
    near = np.flatnonzero(np.abs(x - np.rint(x)) < _PHI_EXACT_BINS)
    if near.size:
        phi = np.mod(_phi(nx[near], ny[near], flip[near]), 2 * math.pi)
        out[near] = np.floor(phi / (2 * math.pi) * PHI_BINS).astype(np.int64) % PHI_BINS
    return out


def votes(
    b_q: np.ndarray,
    b_s: np.ndarray,
    rot_tol_deg: float,
    min_sin_el: float = 0.05,
    theta_bins: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(theta_bin, phi_bin or -1 for 'every phi', match) index arrays of the votes of N
    matches, at every turn or only at `theta_bins`."""
    n = b_q.shape[0]
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    # float32: (N, 180) arrays at half the memory traffic; the bins are 2 x 10 deg wide
    b_q, b_s = b_q.astype(np.float32), b_s.astype(np.float32)
    bins = np.arange(THETA_BINS) if theta_bins is None else np.asarray(theta_bins, np.int64)
    ct, st = _COS_THETA[None, bins], _SIN_THETA[None, bins]
    ux = ct * b_q[:, 0:1] - st * b_q[:, 1:2]
    uy = st * b_q[:, 0:1] + ct * b_q[:, 1:2]
    uz = b_q[:, 2:3]
    sx, sy, sz = b_s[:, 0:1], b_s[:, 1:2], b_s[:, 2:3]
    # pure turn: u close to b_s
    cos_tol = math.cos(math.radians(rot_tol_deg))
    turn = (ux * sx + uy * sy + uz * sz) > cos_tol
    nx, ny, det = _epipolar(ux, uy, uz, sx, sy, sz)
    front, flip = _front_flip(uz[:, 0], sz[:, 0])
    ok = (np.hypot(nx, ny) > min_sin_el) & ~turn & front[:, None] & (np.abs(det) > 1e-6)
    # flatnonzero and divmod: np.nonzero of a 2-D mask takes ten times as long
    voting = np.flatnonzero(ok)
    mi, ti = np.divmod(voting, bins.size)
    phi_bin = _phi_bins(nx.ravel()[voting], ny.ravel()[voting], flip[mi])
    ri, rti = np.divmod(np.flatnonzero(turn), bins.size)
    theta_out = bins[np.concatenate([ti, rti])]
    phi_bins = np.concatenate([phi_bin, np.full(rti.size, -1, np.int64)])
    match_idx = np.concatenate([mi, ri])
    return theta_out, phi_bins, match_idx


def agreeing(
    b_q: np.ndarray, b_s: np.ndarray, theta_bin: int, phi_bin: int, rot_tol_deg: float, pw: int
) -> np.ndarray:
    """Which matches vote in the windowed cell (theta_bin, phi_bin) of PlanarAccumulator
    (a pure turn at theta_bin, or a translation direction within pw bins of phi_bin)."""
    _, pb, mi = votes(b_q, b_s, rot_tol_deg, theta_bins=np.array([theta_bin]))
    dphi = np.abs((pb - phi_bin + PHI_BINS // 2) % PHI_BINS - PHI_BINS // 2)
    ok = np.zeros(b_q.shape[0], bool)
    ok[mi[(pb < 0) | (dphi <= pw)]] = True
    return ok


class PlanarAccumulator:
    """Votes per visit over (theta, phi), summed over the frames of a sweep."""

    def __init__(self, n_visits: int, theta_window: int = 2, phi_window: int = 1) -> None:
        self.acc = np.zeros((n_visits, THETA_BINS, PHI_BINS), np.float32)
        self.turn = np.zeros((n_visits, THETA_BINS), np.float32)
        self.tw, self.pw = theta_window, phi_window
        # the windowed votes and each visit's best, brought up to date for the visits
        # that got votes since (a frame's matches reach a few of a database's visits)
        self._windowed = np.zeros_like(self.acc)
        self._best = np.zeros(n_visits, np.float32)
        self._stale = np.zeros(n_visits, bool)

    def add(
        self, visit: np.ndarray, theta_bins: np.ndarray, phi_bins: np.ndarray, weight: np.ndarray
    ) -> None:
        sel = phi_bins >= 0
        # by flat index: np.add.at on one index array is some five times faster than on three
        cell = (visit[sel] * THETA_BINS + theta_bins[sel]) * PHI_BINS + phi_bins[sel]
        np.add.at(self.acc.reshape(-1), cell, weight[sel])
        np.add.at(self.turn.reshape(-1), visit[~sel] * THETA_BINS + theta_bins[~sel], weight[~sel])
        self._stale[visit] = True

    def windowed(self) -> np.ndarray:
        """(V, THETA, PHI) votes within the window around each cell (circular). A vote
        for every phi (a pure turn) is in every cell of the window: it counts 2 pw + 1
        times, which measured better than once (pure turns are the near-certain matches
        of a robot put down close to where it was taught)."""
        stale = np.nonzero(self._stale)[0]
        if stale.size:
            a = self.acc[stale] + self.turn[stale, :, None]
            for axis, w in ((1, self.tw), (2, self.pw)):
                if w:
                    rolled = [np.roll(a, k, axis=axis) for k in range(-w, w + 1)]
                    a = rolled[0]
                    for r in rolled[1:]:
                        a = a + r
            self._windowed[stale] = a
            self._best[stale] = a.reshape(stale.size, -1).max(axis=1)
            self._stale[stale] = False
        return self._windowed

    def visit_scores(self) -> np.ndarray:
        self.windowed()
        return self._best.copy()

    def peak(self, visit: int) -> tuple[int, int]:
        """The (theta_bin, phi_bin) cell with the visit's most windowed votes."""
        w = self.windowed()[visit]
        t, p = np.unravel_index(int(np.argmax(w)), w.shape)
        return int(t), int(p)

    def rival_turns_deg(
        self, visit: int, share: float, apart_deg: float, most: int = 2
    ) -> list[float]:
        """Turns (degrees, bin centres) of the visit's other vote peaks: each with at least
        `share` of the best turn's votes (at its best translation direction), more than
        `apart_deg` from the best and from each other, at most `most`, best first."""
        profile = self.windowed()[visit].max(axis=1)
        top = float(profile.max())
        if top <= 0:
            return []
        bins = np.arange(THETA_BINS)
        apart = apart_deg * THETA_BINS / 360.0
        taken = [int(np.argmax(profile))]
        out: list[float] = []
        for b in np.argsort(-profile, kind="stable"):
            if len(out) >= most or profile[b] < share * top:
                break
            gaps = np.abs((bins[taken] - b + THETA_BINS // 2) % THETA_BINS - THETA_BINS // 2)
            if gaps.min() > apart:
                taken.append(int(b))
                out.append(float(b) * 360.0 / THETA_BINS)
        return out

    def best_theta_deg(self, visit: int) -> float:
        """The turn with the most votes: the middle of the run of turns that all hold the
        most (matches that agree with a pure turn vote for every turn within the window
        about theirs, so a robot that only turned gets a flat top), else refined between
        bins by a parabola through the peak and its neighbours (the bins are 2 degrees
        wide)."""
        w = self.windowed()[visit]
        t, p = np.unravel_index(int(np.argmax(w)), w.shape)
        top = w[t, p]
        lo = hi = 0
        while lo < THETA_BINS // 2 and w[(t - lo - 1) % THETA_BINS, p] >= top:
            lo += 1
        while hi < THETA_BINS // 2 and w[(t + hi + 1) % THETA_BINS, p] >= top:
            hi += 1
        if lo or hi:
            return float(((t + (hi - lo) / 2.0) * 360.0 / THETA_BINS) % 360.0)
        left, centre, right = w[(t - 1) % THETA_BINS, p], w[t, p], w[(t + 1) % THETA_BINS, p]
        curve = left - 2.0 * centre + right
        shift = 0.5 * (left - right) / curve if curve < 0 else 0.0
        return float(((t + shift) * 360.0 / THETA_BINS) % 360.0)


PHI_FINE_DEG = 0.5  # translation directions are counted in bins this wide
COARSE_MATCHES = 150  # refine_turn's whole-span search looks at about this many


def fit_counts(b_q: np.ndarray, b_s: np.ndarray, theta: np.ndarray, tol_deg: float) -> np.ndarray:
    """For each turn theta[i] (radians), how many matches (b_q, b_s) its best translation
    direction explains: the stored ray within `tol_deg` of the epipolar plane through t
    and the turned query ray, in front of both cameras; a far feature (the two rays agree
    within 2 tol) fits every direction.

    For one turn, a match fits the directions within w of the phi where the plane holds,
    sin w = tol |t x u| / |(u x b_s)_xy| (|t x u| taken at the arc's middle): an arc. The
    best direction is where most arcs overlap, counted in PHI_FINE_DEG bins, so a turn
    costs one pass over the matches, not one per direction."""
    n_t, n = theta.size, b_q.shape[0]
    if n == 0:
        return np.zeros(n_t, np.int64)
    tol = math.radians(tol_deg)
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    qx, qy, qz = b_q[None, :, 0], b_q[None, :, 1], b_q[None, :, 2]
    sx, sy, sz = b_s[None, :, 0], b_s[None, :, 1], b_s[None, :, 2]
    ux, uy = c * qx - s * qy, s * qx + c * qy
    pure = (ux * sx + uy * sy + qz * sz) > math.cos(2.0 * tol)
    nx, ny, _ = _epipolar(ux, uy, qz, sx, sy, sz)
    nxy = np.hypot(nx, ny)
    front, flip = _front_flip(b_q[:, 2], b_s[:, 2])
    arc = np.flatnonzero(~pure & front[None, :] & (nxy > 1e-9))
    ti, mi = np.divmod(arc, n)
    nx, ny, nxy = nx.ravel()[arc], ny.ravel()[arc], nxy.ravel()[arc]
    phi = _phi(nx, ny, flip[mi])
    # |t x u| at the arc's middle: t there is (-ny, nx) / |n_xy| up to its sign
    tu = (nx * uy.ravel()[arc] - ny * ux.ravel()[arc]) / nxy
    w = np.arcsin(np.clip(tol * np.sqrt(np.maximum(0.0, 1.0 - tu * tu)) / nxy, 0.0, 1.0))
    bins = round(360.0 / PHI_FINE_DEG)
    step = math.radians(PHI_FINE_DEG)
    start = np.floor(np.mod(phi - w, 2 * math.pi) / step).astype(np.int64)
    start %= bins
    length = np.floor(2.0 * w / step).astype(np.int64) + 1  # at most half the circle
    end = start + length
    wraps = end > bins
    # +1 where an arc starts, -1 after it ends (an arc past 360 split in two, its second
    # part from 0): the cumulative sum is how many arcs cover each bin
    width = bins + 1
    base = ti * width
    up = np.concatenate([base + start, base[wraps]])
    down = np.concatenate([base + np.minimum(end, bins), base[wraps] + end[wraps] - bins])
    steps = np.bincount(up, minlength=n_t * width) - np.bincount(down, minlength=n_t * width)
    cover = np.cumsum(steps.reshape(n_t, width), axis=1)
    return cast(np.ndarray, cover[:, :bins].max(axis=1) + pure.sum(axis=1))


def refine_turn(
    b_q: np.ndarray,
    b_s: np.ndarray,
    theta0_deg: float,
    span_deg: float = 10.0,
    tol_deg: float = 0.6,
) -> float | None:
    """The turn (degrees) whose best translation direction explains the most matches
    (`fit_counts`), searched within `span_deg` of the voted turn `theta0_deg`; None
    without matches.

    Why: the votes pick the place and the turn to a few degrees, but every feature with
    little parallax votes for its apparent turn at every translation direction, which pulls
    the peak towards the parallax of near features (8 deg in ZInD's garage, 2.5 m apart).
    Counting matches that fit one exact two-view geometry within a fraction of a degree
    does not. A grid, not a local fit: the voted turn can be 10-20 deg off."""
    if b_q.shape[0] == 0:
        return None
    coarse = math.radians(theta0_deg) + np.radians(np.arange(-span_deg, span_deg + 1e-9, 0.5))
    # the coarse grid only has to find the peak: about COARSE_MATCHES, spread evenly
    every = max(1, b_q.shape[0] // COARSE_MATCHES)
    k = fit_counts(b_q[::every], b_s[::every], coarse, tol_deg)
    fine = coarse[int(np.argmax(k))] + np.radians(np.arange(-0.6, 0.6 + 1e-9, 0.1))
    k = fit_counts(b_q, b_s, fine, tol_deg)
    best = fine[k == k.max()]  # the middle of the plateau of best turns
    return float(math.degrees(math.atan2(np.sin(best).mean(), np.cos(best).mean())) % 360.0)


def refine_among(
    b_q: np.ndarray,
    b_s: np.ndarray,
    turns_deg: list[float],
    span_deg: float = 10.0,
    tol_deg: float = 0.6,
) -> float | None:
    """`refine_turn` about each of `turns_deg` (the votes' best turn and its rivals), and
    of what it finds the turn that fits the most matches; the first where they tie.

    Why: the votes can favour a wrong turn by a wide margin where many matches each agree
    loosely with it (a pure turn within the votes' 6 deg window counts at every
    translation direction). On a thesis-like render of ZInD's room 10 the votes put the
    turn 27 deg off (2,840 votes against 1,472 at the true turn) and the refinement,
    searching 10 deg about it, never saw the true turn, the one the exact two-view
    geometry fits best of all turns round the circle (470 matches)."""
    best: tuple[int, float] | None = None
    for t in turns_deg:
        refined = refine_turn(b_q, b_s, t, span_deg, tol_deg)
        if refined is None:
            return None
        k = int(fit_counts(b_q, b_s, np.radians([refined]), tol_deg)[0])
        if best is None or k > best[0]:
            best = (k, refined)
    return None if best is None else best[1]
