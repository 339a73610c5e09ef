"""The votes model's two searches: every stored keypoint (exact) and a faiss HNSW graph."""

import numpy as np
import pytest

from hal.world.equirect import render_view
from vision.config import preset
from vision.database import KeypointDB
from vision.session import Localiser

from .conftest import sweep_frames, visit_of


def _config(search: str):
    cfg = preset("default")
    return cfg.model_copy(update={"votes": cfg.votes.model_copy(update={"search": search})})


@pytest.fixture(scope="module")
def db(tmp_path_factory, panos):
    kdb = KeypointDB(tmp_path_factory.mktemp("votes") / "k.sqlite")
    for place, pano in panos.items():
        kdb.add_visit(place, "A", sweep_frames(pano), preset("default"))
    yield kdb
    kdb.close()


def _sweep(db, search: str, pano, start_deg: float, n: int):
    sweep = Localiser(db, _config(search)).start()
    seen = visit_of(pano, 0.0, seed=7)
    for i in range(n):
        sweep.add_frame(render_view(seen, start_deg + 10 * i, 320, 240), 10.0 * i)
    return sweep


def test_hnsw_search_agrees_with_every_keypoint(db, panos):
    """Eight frames of room1 started at 23 deg: both searches rank room1 first with the
    same stored visit and heading, and HNSW keeps nearly every vote."""
    exact = _sweep(db, "exact", panos["room1"], 23.0, 8)
    hnsw = _sweep(db, "hnsw", panos["room1"], 23.0, 8)
    e, h = exact.finish(), hnsw.finish()
    assert e.best_place == h.best_place == "room1"
    assert exact.best_visit() == hnsw.best_visit()
    assert abs((e.heading_deg - h.heading_deg + 180) % 360 - 180) < 1.0
    ve, vh = exact.scorer.visit_scores(), hnsw.scorer.visit_scores()
    best = exact.best_visit()
    assert vh[best] >= 0.9 * ve[best]
    assert e.status == h.status == "confident"


def test_hnsw_never_accepts_more_than_it_saw(db, panos):
    """A query keypoint can only vote for visits among its k neighbours: with k = 2 the
    ratio test sees at most two candidates, and the scores stay below the exact ones."""
    cfg = _config("hnsw")
    cfg = cfg.model_copy(update={"votes": cfg.votes.model_copy(update={"neighbours": 2})})
    sweep = Localiser(db, cfg).start()
    seen = visit_of(panos["room2"], 0.0, seed=7)
    for i in range(4):
        sweep.add_frame(render_view(seen, 10.0 * i, 320, 240), 10.0 * i)
    exact = _sweep(db, "exact", panos["room2"], 0.0, 4)
    assert np.all(sweep.scorer.visit_scores() <= exact.scorer.visit_scores() + 1e-6)
    assert sweep.finish().ranking[0] == "room2"


@pytest.mark.parametrize(("config", "takes"), [("exact", True), ("hnsw", False)])
def test_only_the_exact_search_takes_products(db, config, takes):
    assert Localiser(db, _config(config)).start().takes_products is takes


def test_the_final_heading_is_refined_on_every_match(db, panos):
    """A sweep that goes on turning after its confident frames refines its heading again
    only once the matches have grown by a quarter; its final answer is refined afresh on
    every match."""
    sweep = _sweep(db, "hnsw", panos["room2"], 41.0, 14)
    scorer = sweep.scorer
    v = scorer.best_visit()
    fresh = scorer.heading_estimate(refine=True, fresh=True)
    # a refinement from earlier frames, not due again for a long while
    voted = scorer.planar.best_theta_deg(v)
    scorer._refined[v] = (10**9, (fresh - scorer.last_heading + 7.0) % 360.0, voted)
    assert scorer.heading_estimate(refine=True) == pytest.approx((fresh + 7.0) % 360.0)
    assert sweep.finish().heading_deg == pytest.approx(fresh, abs=1e-9)


def test_a_heading_is_refined_again_once_its_votes_moved_to_another_turn(db, panos):
    """The votes can move to another turn before the matches grow by a quarter: a
    refinement of the turn they left is refined again, not kept."""
    sweep = _sweep(db, "hnsw", panos["room2"], 41.0, 14)
    scorer = sweep.scorer
    v = scorer.best_visit()
    now = scorer.heading_estimate(refine=True, fresh=True)
    voted = scorer.planar.best_theta_deg(v)
    # refined long ago from a voted turn 30 deg away, at a turn 40 deg away
    scorer._refined[v] = (10**9, (voted + 40.0) % 360.0, (voted + 30.0) % 360.0)
    assert scorer.heading_estimate(refine=True) == pytest.approx(now, abs=1e-9)


def test_visit_matches_keeps_each_visits_matches_in_frame_order() -> None:
    """Frames' matches of interleaved visits: each visit's rays are its own, in the order
    the frames and their matches came, however often they are asked for between frames."""
    from vision.visit_matches import VisitMatches

    rng = np.random.default_rng(3)
    vm, frames = VisitMatches(), []
    for n in (5, 0, 7, 4):
        vi = rng.integers(0, 3, n)
        b_q, b_s = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
        vm.add(vi, b_q, b_s)
        frames.append((vi, b_q, b_s))
        vm.of(1)  # asked for midway: later frames still join on
    for v in (0, 1, 2, 7):
        want_q = np.concatenate([q[vi == v] for vi, q, _ in frames])
        want_s = np.concatenate([s[vi == v] for vi, _, s in frames])
        got_q, got_s = vm.of(v)
        assert (want_q.shape[0], True, True) == (
            vm.count(v),
            np.array_equal(got_q, want_q),
            np.array_equal(got_s, want_s),
        ), v


def test_evidence_looked_at_each_frame_is_the_evidence_of_every_match(db, panos):
    """Twelve frames of room2 from 40 deg, the evidence asked after each: the same
    agreement and view as testing every match of the best visit afresh, and a look made
    while the visit's peak was in another cell is not reused."""
    from vision.planar import agreeing
    from vision.votes import Evidence, _azimuth_span_deg

    sweep = Localiser(db, _config("hnsw")).start()
    seen = visit_of(panos["room2"], 0.0, seed=7)
    got, want = [], []
    for i in range(12):
        sweep.add_frame(render_view(seen, 40.0 + 10 * i, 320, 240), 10.0 * i)
        s = sweep.scorer
        v = s.best_visit()
        if v is None:
            continue
        got.append(s.evidence())
        b_q, b_s = s.matches.of(v)
        t, p = s.planar.peak(v)
        ok = agreeing(b_q, b_s, t, p, s.cfg.offset_window_deg, s.planar.pw)
        want.append(Evidence(float(ok.mean()), _azimuth_span_deg(b_q[ok])))
    # a look made at another cell of the peak (it moved) is not taken for this one's
    s._agreeing[v] = ((t + 1) % 180, p, ~ok)
    assert (len(want) >= 10, want, want[-1]) == (True, got, s.evidence())
