"""The thesis model's pairs found ahead in the benchmark: the same as matching each frame."""

import numpy as np
import pytest

from vision.bench import run_protocol
from vision.bench_corpus import load_corpus
from vision.bench_pairs import VisitPairs, share
from vision.config import preset
from vision.match import Pairs, match_blas
from vision.session import Sweep, build_model

A, B = ("room0", "A"), ("room0", "B")


@pytest.fixture(scope="module")
def corpus(dataset):
    return load_corpus(dataset, preset("thesis"))


def _lists(pairs_list):
    return [(p.q.tolist(), p.d.tolist()) for p in pairs_list]


def test_a_pair_of_visits_asked_the_other_way_round_gives_its_pairs(corpus):
    """B's rows against A's, served from A's against B's, are B's pairs with A."""
    visit_pairs = VisitPairs(corpus.features, 0.35, [(A, B), (B, A)])
    visit_pairs.between(A, B)
    got = visit_pairs.between(B, A)
    assert _lists([match_blas(visit_pairs.rows[B], visit_pairs.rows[A], 0.35)]) == _lists([got])


def test_a_sweep_gets_each_frames_pairs_with_the_model(corpus):
    """The pairs found for a query sweep are each frame's own pairs with the database."""
    db = [k for k in corpus.records if k != B]
    model = build_model([r for k in db for r in corpus.records[k]], preset("thesis"))
    visit_pairs = VisitPairs(corpus.features, 0.35, [])
    want = [match_blas(q, model.desc, 0.35) for q in visit_pairs.frames[B]]
    assert _lists(want) == _lists(visit_pairs.sweep(B, model))


def test_the_pruned_database_gets_its_share(corpus):
    """The pruned model's share: each frame's pairs are its own with that model."""
    records = [r for k in corpus.records if k != B for r in corpus.records[k]]
    cfg = preset("thesis")
    models = {
        p: build_model(
            records,
            cfg.model_copy(update={"score": cfg.score.model_copy(update={"use_pruned": p})}),
        )
        for p in (False, True)
    }
    base = models[False]
    cols = {p: base.source_rows.searchsorted(m.source_rows) for p, m in models.items()}
    visit_pairs = VisitPairs(corpus.features, 0.35, [])
    got = share(models, base, cols, visit_pairs.sweep(B, base))[True]
    want = [match_blas(q, models[True].desc, 0.35) for q in visit_pairs.frames[B]]
    assert _lists(want) == _lists(got)


def test_a_frame_given_its_pairs_scores_as_if_matched(corpus):
    """A sweep fed each frame's pairs found ahead decides as one that matches them."""
    model = build_model(
        [r for k in corpus.records if k != B for r in corpus.records[k]], preset("thesis")
    )
    found = VisitPairs(corpus.features, 0.35, []).sweep(B, model)
    matched, given = Sweep(model, preset("thesis")), Sweep(model, preset("thesis"))
    for i, f in enumerate(corpus.features[B]):
        want = matched.add_features(f, 10.0 * i)
        got = given.add_features(f, 10.0 * i, pairs=found[i])
        assert (want.scores, want.ranking, want.status) == (got.scores, got.ranking, got.status)


def test_the_votes_model_refuses_threshold_pairs(corpus):
    cfg = preset("default")
    model = build_model(corpus.records[A], cfg)
    none = np.zeros(0, np.int64)
    with pytest.raises(ValueError, match="nearest neighbours"):
        Sweep(model, cfg).add_features(corpus.features[B][0], 0.0, pairs=Pairs(none, none))


def test_shared_work_gives_the_results_of_matching_each_frame_alone(corpus):
    """The k-fold with every frame timed (matched alone) and with none: the same results."""
    alone = run_protocol(corpus, preset("thesis"), "kfold", timing_frames=10**6)
    shared = run_protocol(corpus, preset("thesis"), "kfold", timing_frames=0)
    assert [r["queries"] for r in alone] == [r["queries"] for r in shared]
