"""Judging a benchmark's answers: each query sweep's result (right or wrong, its first
confident decision, its heading error against the renderer's truth, how far it stood from
the places taught) and a run's summary of them (docs/bench.md "Output").
"""

from __future__ import annotations

import math
import statistics
from typing import Any

from vision.bench_corpus import Corpus, Fold
from vision.heading import wrap180
from vision.session import Model, Sweep


def true_heading(
    corpus: Corpus, query: tuple[str, str], stored_visit: tuple[str, str], frame: int = -1
) -> float | None:
    """Ground truth from truth.json: where the query's `frame` truly pointed (the last by
    default), in the frame of the stored sweep's first (both headings are the renderer's
    true ones, so a robot whose turns drift from its odometry is judged by where it
    points)."""
    t = {(v.place, v.visit): v.truth for v in corpus.visits}
    q, s = t.get(query) or {}, t.get(stored_visit) or {}
    if not q.get("headings_deg") or "start_heading_deg" not in s:
        return None
    return wrap180(float(q["headings_deg"][frame]) - float(s["start_heading_deg"]))


def query_result(
    corpus: Corpus,
    fold: Fold,
    q: tuple[str, str],
    sweep: Sweep,
    frames: list[dict[str, Any]],
    model: Model,
) -> dict[str, Any]:
    final = sweep.finish()
    first = next((f for f in frames if f["status"] == "confident"), None)
    # the area the robot is sure of first (a sure place is a sure area)
    sure = next((f for f in frames if f["area_safe"] or f["status"] == "confident"), None)

    def area_of(place: str | None) -> str | None:
        return corpus.areas.get(place, place) if place else place  # else its own

    heading_err = None
    bv = sweep.best_visit()
    if final.best_place == q[0] and bv is not None and final.heading_deg is not None:
        true = true_heading(corpus, q, model.visit_names[bv], frames[-1]["index"])
        if true is not None:
            heading_err = abs(wrap180(final.heading_deg - true))
    # the heading the robot acts on: at its first confident decision, in that frame's visit
    decision_err = None
    if first is not None and first["best"] == q[0] and first["heading_est_deg"] is not None:
        true = true_heading(corpus, q, tuple(first["heading_visit"]), first["index"])
        if true is not None:
            decision_err = abs(wrap180(first["heading_est_deg"] - true))
    return {
        "fold": fold.name,
        "place": q[0],
        "visit": q[1],
        "correct": final.best_place == q[0],
        **nearest_taught(corpus, fold, q, final.best_place),
        "final_ranking": final.ranking,
        "ratio": final.ratio,
        # the sweep's last word: a sweep sure part way may end unknown (`confident` is its
        # first sure frame)
        "final_status": final.status,
        "confident": None
        if first is None
        else {
            "place": first["best"],
            "frame": frames.index(first) + 1,
            "correct": first["best"] == q[0],
        },
        "heading_error_deg": heading_err,
        "heading_error_at_decision_deg": decision_err,
        # where the dataset has areas: the final answer's area, and the first sure one
        "area_correct": area_of(final.best_place) == area_of(q[0]) if corpus.areas else None,
        "area_confident": None
        if not corpus.areas or sure is None
        else {
            "area": area_of(sure["best"]),
            "frame": frames.index(sure) + 1,
            "correct": area_of(sure["best"]) == area_of(q[0]),
        },
        "frames": frames,
    }


def nearest_taught(
    corpus: Corpus, fold: Fold, q: tuple[str, str], answer: str | None
) -> dict[str, Any]:
    """How far (m) the query stood from the nearest stored visit of its own place and of
    the answered place, where truth.json gives world positions: a wrong answer that names
    a place taught nearer to the robot than its own is a mistake of the labels' kind (open
    plan, doorways), not a far-off one."""
    pos = {
        (v.place, v.visit): (v.truth["world_x_m"], v.truth["world_y_m"])
        for v in corpus.visits
        if v.truth and "world_x_m" in v.truth
    }
    if q not in pos:
        return {"nearest_own_m": None, "nearest_answer_m": None, "nearest_place": None}
    # another floor's places share x and y: positions compare within the query's level
    level = {(v.place, v.visit): v.truth.get("level", "") for v in corpus.visits if v.truth}
    taught = [
        (math.dist(pos[q], pos[k]), k[0]) for k in fold.db if k in pos and level[k] == level[q]
    ]

    def nearest(place: str | None) -> float | None:
        d = [m for m, p in taught if p == place]
        return round(min(d), 3) if d else None

    return {
        "nearest_own_m": nearest(q[0]),
        "nearest_answer_m": nearest(answer),
        # the place of the nearest stored visit: what a robot that knew exactly where it
        # stood would answer by position alone
        "nearest_place": min(taught)[1] if taught else None,
    }


def summarise(results: list[dict[str, Any]], db_keypoints: int) -> dict[str, Any]:
    n = len(results)
    conf = [r["confident"] for r in results]
    right = sum(1 for c in conf if c and c["correct"])
    wrong = sum(1 for c in conf if c and not c["correct"])
    frames_needed = [c["frame"] for c in conf if c]
    herr = [r["heading_error_deg"] for r in results if r["heading_error_deg"] is not None]
    derr = [
        r["heading_error_at_decision_deg"]
        for r in results
        if r.get("heading_error_at_decision_deg") is not None
    ]
    nearer = [
        r
        for r in results
        if not r["correct"]
        and r["nearest_answer_m"] is not None
        and r["nearest_own_m"] is not None
        and r["nearest_answer_m"] <= r["nearest_own_m"]
    ]
    placed = [r for r in results if r.get("nearest_place") is not None]
    positioned = placed or [r for r in results if r.get("nearest_own_m") is not None]
    # the answer after every frame, where the sweep went on turning after a first sure one
    # (`robotctl sweep --full`): judged again on all of them, a sweep may end unknown
    ended = [r for r in results if r.get("final_status") is not None]
    ended_sure = [r for r in ended if r["final_status"] == "confident"]
    in_areas = [r for r in results if r.get("area_correct") is not None]
    sure = [r["area_confident"] for r in in_areas if r["area_confident"]]
    return {
        "queries": n,
        "top1": sum(r["correct"] for r in results),
        "top1_rate": (sum(r["correct"] for r in results) / n) if n else None,
        "confident_right": right,
        "confident_wrong": wrong,
        "unknown": n - right - wrong,
        "confident_rate": (right + wrong) / n if n else None,
        "full_sweep_confident_right": sum(r["correct"] for r in ended_sure) if ended else None,
        "full_sweep_confident_wrong": sum(not r["correct"] for r in ended_sure) if ended else None,
        "frames_to_decision": frames_needed,
        "frames_to_decision_median": statistics.median(frames_needed) if frames_needed else None,
        "heading_error_median_deg": statistics.median(herr) if herr else None,
        "heading_error_at_decision_median_deg": statistics.median(derr) if derr else None,
        # top-1 mistakes naming a place taught at least as near as the query's own; null
        # where no query has positions (truth.json): not measured, rather than none found
        "wrong_answer_taught_nearer": len(nearer) if positioned else None,
        # a reference, not ours: how many queries the place taught nearest to them names
        # (how far labels follow position on this dataset)
        "nearest_place_top1": sum(r["nearest_place"] == r["place"] for r in placed)
        if placed
        else None,
        # where the dataset has areas (open-plan spaces of several places): the same
        # judged by area, a place outside any being its own
        "area_top1": sum(r["area_correct"] for r in in_areas) if in_areas else None,
        "area_confident_right": sum(c["correct"] for c in sure) if in_areas else None,
        "area_confident_wrong": sum(not c["correct"] for c in sure) if in_areas else None,
        "area_frames_to_decision_median": statistics.median(c["frame"] for c in sure)
        if sure
        else None,
        "db_keypoints": db_keypoints,
        "extract_ms_per_frame": None,
        "match_ms_per_frame": None,
        "worker_over_extract": None,  # where a run timed frames (`run_protocol`)
        "timed_frames": 0,  # how many
    }


# the normal quantile of a two-sided 95 % interval
Z95 = 1.959963984540054


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float] | None:
    """The Wilson score interval (95 % by default) of a rate seen as `k` of `n`: where the
    true rate lies, given so few queries (16 queries seeing 8 right: 0.28-0.72). Unlike
    k/n +- z*sd it stays within 0-1 and is not empty at 0 or n. None for no queries."""
    if n <= 0:
        return None
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def median_interval(values: list[float], level: float = 0.95) -> tuple[float, float] | None:
    """A distribution-free interval of the median (at least `level` sure) from the values'
    order statistics: the k-th smallest and the k-th largest, k the largest with
    P(Binomial(n, 1/2) < k) <= (1 - level) / 2. None where there are too few values for
    one (below 6 at 95 %: even the smallest and largest are not that sure)."""
    n = len(values)
    tail = (1 - level) / 2
    below, k = 0.0, 0  # P(B < k+1), accumulated
    while k < n:
        below += math.comb(n, k) / 2**n
        if below > tail:
            break
        k += 1
    if k == 0:
        return None
    xs = sorted(values)
    return xs[k - 1], xs[n - k]


def mcnemar(only_a: int, only_b: int) -> float:
    """McNemar's exact test of two configurations run on the same queries: the two-sided
    p-value that queries right under one only (`only_a`, `only_b`: the discordant pairs)
    split this unevenly where both were as good (each discordant query a fair coin). Paired,
    so sharper than comparing two intervals: 14 against 0 gives 2 / 2**14 = 0.00012, 3
    against 1 gives 0.625, no query right under one only 1."""
    n, k = only_a + only_b, min(only_a, only_b)
    if n == 0:
        return 1.0
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)


def told_apart(
    a: tuple[float, tuple[float, float]], b: tuple[float, tuple[float, float]]
) -> bool | None:
    """Whether two runs' rates (each `(rate, its 95 % interval)`) differ beyond what their
    queries allow: True where the intervals do not overlap (a difference the counts
    show), False where each rate lies within the other's interval (the counts cannot
    tell them apart), None in between (neither is safe to say)."""
    (ra, (la, ha)), (rb, (lb, hb)) = a, b
    if ha < lb or hb < la:
        return True
    if la <= rb <= ha and lb <= ra <= hb:
        return False
    return None
