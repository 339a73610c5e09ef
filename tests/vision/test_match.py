"""Threshold matching: the definition, and fast paths that must give the same pairs."""

import cv2
import numpy as np
import pytest

from vision.config import ExtractConfig, preset
from vision.extract import extract, extract_all
from vision.match import (
    match,
    match_blas,
    match_dots,
    match_plain,
    matches_per_set,
    split_frames,
    unit_descriptors,
)


def _unit(v):
    v = np.asarray(v, np.float32)
    return v / np.linalg.norm(v)


def _pair(angle_dist: float) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors whose Euclidean distance is `angle_dist`."""
    theta = 2 * np.arcsin(angle_dist / 2)
    a = np.zeros(128, np.float32)
    a[0] = 1
    b = np.zeros(128, np.float32)
    b[0], b[1] = np.cos(theta), np.sin(theta)
    return a[None], b[None]


def test_unit_descriptors_have_length_one():
    """OpenCV's ~512-long descriptors become unit rows."""
    d = np.full((3, 128), 45, np.uint8)
    assert np.allclose(1.0, np.linalg.norm(unit_descriptors(d), axis=1))


def test_distance_below_threshold_matches():
    """Distance 0.30 < 0.35: one pair."""
    q, db = _pair(0.30)
    assert 1 == len(match_plain(q, db, 0.35))


def test_distance_above_threshold_does_not_match():
    """Distance 0.40 > 0.35: no pair."""
    q, db = _pair(0.40)
    assert 0 == len(match_plain(q, db, 0.35))


def test_fast_paths_agree_on_the_boundary():
    """Distances a hair either side of 0.35 are decided the same by every path."""
    qs, dbs = [], []
    for d in (0.3499, 0.34999, 0.35001, 0.3501, 0.2, 0.5):
        q, db = _pair(d)
        qs.append(q[0])
        dbs.append(db[0])
    q, db = np.array(qs), np.array(dbs)
    plain = match_plain(q, db, 0.35)
    fast_paths = (
        match_blas(q, db, 0.35),
        match_blas(q, db, 0.35, block=4),
        match_dots(q, db, q @ db.T, 0.35),
    )
    for fast in fast_paths:
        assert (plain.q.tolist(), plain.d.tolist()) == (fast.q.tolist(), fast.d.tolist())


@pytest.fixture(scope="module")
def real_frames(panos) -> tuple[np.ndarray, np.ndarray]:
    """Unit descriptors of two overlapping 320x240 views of one synthetic room."""
    from hal.world.equirect import render_view

    pano = panos["room0"]
    a = unit_descriptors(extract(render_view(pano, 0, 320, 240)).descriptors)
    b = unit_descriptors(extract(render_view(pano, 10, 320, 240)).descriptors)
    return a, b


def test_fast_paths_give_the_same_pairs_on_real_images(real_frames):
    """BLAS finds exactly the plain path's pairs between two real frames."""
    a, b = real_frames
    plain = match_plain(a, b, 0.35)
    blas = match_blas(a, b, 0.35)
    assert len(plain) > 20
    assert (plain.q.tolist(), plain.d.tolist()) == (blas.q.tolist(), blas.d.tolist())


def test_blocks_of_database_rows_give_the_same_pairs(real_frames):
    """Products taken 37 database rows at a time (a partial last block) find the same pairs."""
    a, b = real_frames
    plain = match_plain(a, b, 0.35)
    blocked = match_blas(a, b, 0.35, block=37)
    assert (plain.q.tolist(), plain.d.tolist()) == (blocked.q.tolist(), blocked.d.tolist())


def test_precomputed_products_give_the_same_pairs(real_frames):
    """Products computed by the caller (the benchmark's shared ones) find the same pairs."""
    a, b = real_frames
    plain = match_plain(a, b, 0.35)
    given = match_dots(a, b, a @ b.T, 0.35)
    assert (plain.q.tolist(), plain.d.tolist()) == (given.q.tolist(), given.d.tolist())


def test_frames_matched_together_get_their_own_pairs(real_frames):
    """Three frames (one without keypoints) matched as one: each gets its own plain pairs."""
    a, b = real_frames
    got = split_frames(match_blas(np.concatenate([a, b, b[:0]]), b, 0.35), [len(a), len(b), 0])
    want = [match_plain(a, b, 0.35), match_plain(b, b, 0.35), match_plain(b[:0], b, 0.35)]
    assert [(w.q.tolist(), w.d.tolist()) for w in want] == [
        (g.q.tolist(), g.d.tolist()) for g in got
    ]


def test_swapped_pairs_are_the_other_sides_pairs(real_frames):
    """Pairs of a with b, swapped, are the pairs of b with a."""
    a, b = real_frames
    got, want = match_blas(a, b, 0.35).swapped(), match_plain(b, a, 0.35)
    assert (want.q.tolist(), want.d.tolist()) == (got.q.tolist(), got.d.tolist())


def test_auto_uses_blas_for_small_databases():
    """auto gives the same pairs as plain."""
    rng = np.random.default_rng(0)
    base = rng.normal(size=(50, 128)).astype(np.float32)
    q = unit_descriptors(np.abs(base + rng.normal(0, 0.05, base.shape)))
    db = unit_descriptors(np.abs(base))
    assert match_plain(q, db, 0.35).d.tolist() == match(q, db, 0.35).d.tolist()


def test_suppression_counts_a_database_keypoint_once():
    """Two query keypoints matching one database keypoint: m = 1 (suppressed), 2 (thesis)."""
    v = _unit(np.arange(128))
    q = np.stack([v, v])
    db = np.stack([v, _unit(np.arange(128)[::-1])])
    pairs = match_plain(q, db, 0.35)
    sets = np.array([0, 1])
    assert [1, 0] == matches_per_set(pairs, sets, 2, suppress_multiple=True).tolist()
    assert [2, 0] == matches_per_set(pairs, sets, 2, suppress_multiple=False).tolist()


def test_extract_returns_keypoint_fields_and_uint8_descriptors(panos):
    """x, y, size, angle, response, octave per keypoint; 128 uint8 per descriptor."""
    f = extract(cv2.cvtColor(panos["room1"][:240, :320], cv2.COLOR_BGR2GRAY))
    assert (f.keypoints.shape[1], f.descriptors.shape[1], f.descriptors.dtype) == (6, 128, np.uint8)


def test_configurations_detecting_alike_extract_what_each_would_alone(panos):
    """Keypoints detected once for the thesis, upright and RootSIFT settings: same features."""
    image = panos["room2"][:240, :320]
    cfgs = [preset("thesis").extract, preset("default").extract, ExtractConfig(root_sift=True)]
    alone = [extract(image, cfg) for cfg in cfgs]
    together = extract_all(image, cfgs)
    assert [(a.keypoints.tolist(), a.descriptors.tolist()) for a in alone] == [
        (t.keypoints.tolist(), t.descriptors.tolist()) for t in together
    ]
