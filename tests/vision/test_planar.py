"""Planar two-view geometry: the exact-fit count and the heading refinement built on it."""

import math

import numpy as np
import pytest

from vision.planar import (
    PHI_BINS,
    PlanarAccumulator,
    _epipolar,
    _front_flip,
    _phi,
    _phi_bins,
    agreeing,
    fit_counts,
    refine_among,
    refine_turn,
    votes,
)


def _rz(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _scene(turn_deg, t_xy, n=300, outliers=0.3, noise_deg=0.03, near=(1.0, 3.0), seed=0):
    """Matches of points in a room seen from a query camera at the origin and a stored
    camera at `t_xy` (m); `turn_deg` takes query rays into the stored frame (the scorer's
    theta). Points 1-3 m away, elevations within +-25 deg, a share of random outliers."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(0, 2 * math.pi, n)
    el = rng.uniform(-0.45, 0.45, n)
    r = rng.uniform(*near, n)
    p_s = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)
    b_s = _unit(p_s)
    # the query camera stands at -t in the stored frame, turned by -turn
    p_q = (p_s + np.array([t_xy[0], t_xy[1], 0.0])) @ _rz(turn_deg)  # R^T (p + t)
    b_q = _unit(p_q)
    b_q = _unit(b_q + rng.normal(0, math.radians(noise_deg), b_q.shape))
    bad = rng.random(n) < outliers
    b_q[bad] = _unit(rng.normal(size=(bad.sum(), 3)) * [1, 1, 0.3])
    return b_q, b_s, ~bad


def _brute(b_q, b_s, theta_rad, tol_deg, phi_step_deg=0.05):
    """Inliers of the best translation direction, every direction tried."""
    tol = math.radians(tol_deg)
    u = b_q @ _rz(math.degrees(theta_rad)).T
    best = 0
    pure = (u * b_s).sum(1) > math.cos(2 * tol)
    # lam_s b_s - lam_q u = t, least squares in the horizontal plane: its matrix is the
    # same for every direction, so it is inverted once, and 200 directions are tried at a
    # time (one direction a step, solving it anew, took 5 times the CPU for the same counts)
    a_inv = np.linalg.inv(np.stack([b_s[:, :2], -u[:, :2]], axis=2))
    phis = np.radians(np.arange(0, 360, phi_step_deg))
    for chunk in np.array_split(phis, math.ceil(len(phis) / 200)):
        t = np.stack([np.cos(chunk), np.sin(chunk), np.zeros_like(chunk)], axis=1)
        n = np.cross(t[:, None, :], u[None, :, :])  # (direction, match, 3)
        dist = np.abs((n * b_s).sum(2)) / np.linalg.norm(n, axis=2)
        lam = np.einsum("mij,pj->pmi", a_inv, t[:, :2])
        front = (lam[..., 0] > 0) & (lam[..., 1] > 0)
        best = max(best, int(((dist < tol) & front | pure).sum(1).max()))
    return best


@pytest.mark.parametrize("turn, t", [(37.0, (1.5, 0.8)), (-120.0, (-0.4, 2.0)), (5.0, (0.0, 0.0))])
def test_fit_counts_agrees_with_trying_every_direction(turn, t):
    b_q, b_s, _ = _scene(turn, t, n=200)
    theta = np.radians([turn, turn + 0.3, turn + 2.0])
    got = fit_counts(b_q, b_s, theta, 0.3)
    want = [_brute(b_q, b_s, th, 0.3) for th in theta]
    # arcs counted in 0.5 deg bins may take in a match or two at their ends; away from
    # the true turn, wide arcs (their width taken at the middle) a few more
    assert np.all(np.abs(got[:2] - want[:2]) <= 3), (got, want)
    assert abs(got[2] - want[2]) <= 0.05 * len(b_q), (got, want)
    assert got[0] > got[2]


def test_the_true_turn_fits_the_most_matches():
    b_q, b_s, inl = _scene(64.0, (1.2, -1.7))
    theta = np.radians(np.arange(44.0, 84.0, 0.5))
    k = fit_counts(b_q, b_s, theta, 0.3)
    assert abs(math.degrees(theta[int(np.argmax(k))]) - 64.0) <= 0.5
    assert k.max() >= 0.95 * inl.sum()


@pytest.mark.parametrize("start_offset", [-9.0, 0.0, 7.5])
def test_refine_turn_recovers_the_turn_from_a_voted_guess(start_offset):
    """Near features 2.5 m apart, as in ZInD's garage: from a guess up to 9 deg off, the
    refined turn is within 0.1 deg."""
    b_q, b_s, _ = _scene(212.0, (2.0, 1.5), near=(0.8, 2.5))
    got = refine_turn(b_q, b_s, 212.0 + start_offset, span_deg=10.0, tol_deg=0.3)
    assert abs((got - 212.0 + 180) % 360 - 180) < 0.1


def test_refine_turn_beats_the_votes_where_near_features_have_parallax():
    """The accumulator's peak is pulled by features whose parallax is inside its turn
    window; the refined turn is not."""
    true = 30.0
    b_q, b_s, _ = _scene(true, (2.4, 0.3), n=400, near=(1.0, 2.0), seed=3)
    acc = PlanarAccumulator(1, theta_window=0, phi_window=1)
    tb, pb, mi = votes(b_q, b_s, 6.0)
    acc.add(np.zeros(mi.size, np.int64), tb, pb, np.ones(mi.size, np.float32))
    voted = acc.best_theta_deg(0)
    refined = refine_turn(b_q, b_s, voted)
    assert abs(refined - true) < 0.2
    assert abs(refined - true) < abs(voted - true)


def _loose(turn_deg, n, spread_deg, seed=5):
    """Matches that agree with a pure turn only loosely (far features, each off by a few
    degrees): each votes at every translation direction of the turns within the votes'
    window, and fits no exact geometry."""
    rng = np.random.default_rng(seed)
    az, el = rng.uniform(0, 2 * math.pi, n), rng.uniform(-0.3, 0.3, n)
    b_s = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    b_q = _unit(b_s @ _rz(turn_deg) + rng.normal(0, math.radians(spread_deg), b_s.shape))
    return b_q, b_s


def test_a_rival_vote_peak_is_refined_too_and_the_better_fit_wins():
    """Many loosely agreeing matches outvote the true turn's exact ones by far (the votes
    put the turn 27 deg off on a thesis-like render of ZInD's room 10); the true turn is
    a rival peak of the votes, and of the two refined turns it fits the most matches."""
    true, wrong = 30.0, 57.0
    b_q, b_s, _ = _scene(true, (1.6, 0.6), n=200, outliers=0.0, seed=4)
    l_q, l_s = _loose(wrong, 150, 2.0)
    b_q, b_s = np.vstack([b_q, l_q]), np.vstack([b_s, l_s])
    acc = PlanarAccumulator(1, theta_window=0, phi_window=1)
    tb, pb, mi = votes(b_q, b_s, 6.0)
    acc.add(np.zeros(mi.size, np.int64), tb, pb, np.ones(mi.size, np.float32))
    voted = acc.best_theta_deg(0)
    assert abs(voted - wrong) < 4.0
    rivals = acc.rival_turns_deg(0, share=0.25, apart_deg=20.0)
    assert any(abs(r - true) < 10.0 for r in rivals), rivals  # within the refinement's span
    alone = refine_turn(b_q, b_s, voted)
    got = refine_among(b_q, b_s, [voted, *rivals])
    assert abs(alone - true) > 15.0  # searching about the voted turn never sees it
    assert abs(got - true) < 0.3


def test_rivals_do_not_move_a_turn_the_votes_had_right():
    """In a scene with one turn the votes' shoulders are rival peaks too (every match
    fits some translation direction at any turn); refining them as well keeps the turn."""
    b_q, b_s, _ = _scene(30.0, (1.6, 0.6), n=200, outliers=0.2, seed=4)
    acc = PlanarAccumulator(1, theta_window=0, phi_window=1)
    tb, pb, mi = votes(b_q, b_s, 6.0)
    acc.add(np.zeros(mi.size, np.int64), tb, pb, np.ones(mi.size, np.float32))
    voted = acc.best_theta_deg(0)
    rivals = acc.rival_turns_deg(0, share=0.25, apart_deg=20.0)
    assert rivals
    assert refine_among(b_q, b_s, [voted, *rivals]) == refine_turn(b_q, b_s, voted)


def test_refine_turn_without_matches_is_none():
    empty = np.zeros((0, 3))
    assert refine_turn(empty, empty, 10.0) is None
    assert fit_counts(empty, empty, np.radians([1.0, 2.0]), 0.3).tolist() == [0, 0]


def test_votes_peak_at_the_true_turn_and_translation_direction():
    # the query camera 1.5 m along -x of the stored one: phi, the direction from the
    # stored camera to the query camera in the stored frame, is 180 deg
    b_q, b_s, _ = _scene(35.0, (1.5, 0.0), outliers=0.0)
    acc = PlanarAccumulator(1, theta_window=0, phi_window=1)
    tb, pb, mi = votes(b_q, b_s, 6.0)
    acc.add(np.zeros(mi.size, np.int64), tb, pb, np.ones(mi.size, np.float32))
    t, p = np.unravel_index(int(np.argmax(acc.windowed()[0])), acc.windowed()[0].shape)
    assert abs(t * 2.0 - 35.0) <= 2.0
    assert abs(p * 10.0 + 5.0 - 180.0) <= 10.0


def test_the_matches_of_the_true_geometry_agree_and_random_ones_mostly_do_not():
    """At the accumulator's peak, the matches of the scene agree (they vote there) and few
    of the random ones do: the fraction a decision rule can ask for (vision.votes)."""
    b_q, b_s, inl = _scene(35.0, (1.5, 0.0), outliers=0.3, seed=4)
    acc = PlanarAccumulator(1, theta_window=0, phi_window=1)
    tb, pb, mi = votes(b_q, b_s, 6.0)
    acc.add(np.zeros(mi.size, np.int64), tb, pb, np.ones(mi.size, np.float32))
    t, p = acc.peak(0)
    ok = agreeing(b_q, b_s, t, p, 6.0, 1)
    # (a match near the horizon fixes no translation direction: it agrees as a turn only)
    assert ok[inl].mean() > 0.8
    assert ok[~inl].mean() < 0.25
    # the votes at one turn are those of every turn there
    one = votes(b_q, b_s, 6.0, theta_bins=np.array([t]))
    at_t = tb == t
    assert sorted(zip(one[2], one[1], strict=True)) == sorted(zip(mi[at_t], pb[at_t], strict=True))


def test_accumulator_keeps_the_windowed_votes_of_every_visit_up_to_date():
    # votes added in batches to some visits at a time: the windowed votes and the visit
    # scores must equal those computed from all the votes at once
    rng = np.random.default_rng(3)
    batches = []
    for _ in range(6):
        n = 400
        batches.append(
            (
                rng.integers(0, 5, n),
                rng.integers(0, 180, n),
                np.where(rng.random(n) < 0.3, -1, rng.integers(0, 36, n)),
                rng.random(n).astype(np.float32),
            )
        )
    live = PlanarAccumulator(5, theta_window=1, phi_window=1)
    for i, b in enumerate(batches):
        live.add(*b)
        if i % 2:
            live.visit_scores()  # read in between, as a sweep does after each frame
    whole = PlanarAccumulator(5, theta_window=1, phi_window=1)
    whole.add(*(np.concatenate(x) for x in zip(*batches, strict=True)))
    assert np.allclose(live.windowed(), whole.windowed(), atol=1e-4)
    assert np.allclose(live.visit_scores(), whole.visit_scores(), atol=1e-4)
    # from first principles: a pure-turn vote fills every phi, then the window sums
    a = whole.acc + whole.turn[:, :, None]
    want = sum(np.roll(np.roll(a, i, 1), j, 2) for i in (-1, 0, 1) for j in (-1, 0, 1))
    assert np.allclose(whole.windowed(), want, atol=1e-3)


def test_in_front_and_flip_are_those_of_the_solved_depths():
    """`_front_flip` reads both from the rays' elevations alone: here the depths are
    solved (lam_s b_s - lam_q u = t in the horizontal plane) for t = (-ny, nx) / |n_xy|."""
    rng = np.random.default_rng(3)
    u, s = _unit(rng.normal(size=(2000, 3))), _unit(rng.normal(size=(2000, 3)))
    nx, ny, det = _epipolar(u[:, 0], u[:, 1], u[:, 2], s[:, 0], s[:, 1], s[:, 2])
    t = np.stack([-ny, nx], axis=1) / np.hypot(nx, ny)[:, None]
    a = np.stack([s[:, :2], -u[:, :2]], axis=2)
    lam = np.linalg.solve(a, t[..., None])[..., 0]
    front, flip = _front_flip(u[:, 2], s[:, 2])
    assert np.array_equal(front, lam[:, 0] * lam[:, 1] > 0)
    assert np.array_equal(flip[front], lam[front, 0] < 0)
    assert np.abs(det).min() > 0  # no degenerate pair among them


def test_phi_bins_are_the_bins_of_arctan2_at_and_beside_every_edge():
    """cv2.phase is only good to 0.3 deg: directions near a bin's edge take arctan2's bin."""
    edges = np.radians(np.arange(0.0, 360.0, 360.0 / PHI_BINS))
    ang = np.concatenate(
        [edges + d for d in np.radians([-0.4, -0.01, -1e-5, 0.0, 1e-5, 0.01, 0.4, 5.0])]
    )
    ang = np.concatenate([ang, np.random.default_rng(4).uniform(0, 2 * math.pi, 5000)])
    # phi = atan2(nx, -ny) (+ pi where flipped)
    nx, ny = np.sin(ang).astype(np.float32), -np.cos(ang).astype(np.float32)
    for flip in (np.zeros(ang.size, bool), np.ones(ang.size, bool)):
        phi = np.mod(_phi(nx, ny, flip), 2 * math.pi)
        exact = np.floor(phi / (2 * math.pi) * PHI_BINS).astype(np.int64) % PHI_BINS
        assert np.array_equal(_phi_bins(nx, ny, flip), exact)
    assert _phi_bins(nx[:0], ny[:0], flip[:0]).size == 0
