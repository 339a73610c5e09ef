"""How sure the benchmark's counts are: each run's rates with their 95 % intervals, and
which measures two configurations run alike tell apart (printed under the table).
"""

from __future__ import annotations

import statistics
from typing import Any

from vision.bench_judge import mcnemar, median_interval, told_apart, wilson


def _pct(interval: tuple[float, float]) -> str:
    return f"{100 * interval[0]:.0f}-{100 * interval[1]:.0f} %"


def _measures(
    run: dict[str, Any],
) -> dict[str, tuple[str, tuple[float, tuple[float, float]] | None]]:
    """A run's rates for `how_sure_lines`: name: (as said, (rate, its 95 % interval) or
    None where there is none)."""
    s, n = run["summary"], run["summary"]["queries"]
    out: dict[str, tuple[str, tuple[float, tuple[float, float]] | None]] = {}
    counts = (
        [("false alarms", s["confident_wrong"])]
        if run["protocol"] == "lopo"
        else [("top-1", s["top1"]), ("confident right", s["confident_right"])]
    )
    for name, k in counts:
        ci = wilson(k, n)
        out[name] = (f"{k}/{n} ({_pct(ci)})" if ci else f"{k}/{n}", (k / n, ci) if ci else None)
    frames = s["frames_to_decision"]
    if frames:
        med, ci_m = statistics.median(frames), median_interval(frames)
        said = (
            f"{med:g} ({ci_m[0]:g}-{ci_m[1]:g})" if ci_m else f"{med:g} (too few for an interval)"
        )
        out["frames"] = (said, (med, ci_m) if ci_m else None)
    return out


def how_sure_lines(result: dict[str, Any]) -> list[str]:
    """How sure the counts are: each run's rates with their 95 % intervals (Wilson; the
    median frames' from order statistics), and, for two configurations run alike (same
    protocol and database), which measures their queries tell apart (intervals apart)
    and which not (each within the other's interval)."""
    runs = [(c["config"], r) for c in result["configs"] for r in c["runs"] if r["queries"]]
    if not runs:
        return []
    out = [
        "How sure, from this many queries (95 % intervals: Wilson's for the counts, the "
        "order statistics' for the median frames):"
    ]
    measured = {}
    for name, run in runs:
        m = measured[(name, run["protocol"], run["pruned"])] = _measures(run)
        db = "pruned" if run["pruned"] else "unpruned"
        out.append(
            f"  {name} {run['protocol']} {db}: " + ", ".join(f"{k} {v[0]}" for k, v in m.items())
        )
    for i, (a, run) in enumerate(runs):
        for b, other in runs[i + 1 :]:
            if (other["protocol"], other["pruned"]) != (run["protocol"], run["pruned"]):
                continue
            ma, mb = (
                measured[(a, run["protocol"], run["pruned"])],
                measured[(b, run["protocol"], run["pruned"])],
            )
            said: dict[bool, list[str]] = {True: [], False: []}
            for k in ma.keys() & mb.keys():
                ra, rb = ma[k][1], mb[k][1]
                verdict = None if ra is None or rb is None else told_apart(ra, rb)
                if verdict is not None:
                    said[verdict].append(k)
            parts = [
                f"{'apart' if v else 'not told apart'}: {', '.join(k for k in ma if k in said[v])}"
                for v in (True, False)
                if said[v]
            ]
            paired = paired_line(a, run, b, other)
            if parts or paired:
                db = "pruned" if run["pruned"] else "unpruned"
                n = run["summary"]["queries"]
                verdicts = "; ".join(parts) or "the intervals say neither apart nor not told apart"
                out.append(f"  {a} vs {b}, {run['protocol']} {db}, {n} queries: {verdicts}")
            if paired:
                out.append(paired)
    return out


def _hits(run: dict[str, Any]) -> dict[str, dict[tuple[str, str, str], bool]]:
    """Per query (fold, place, visit), whether each counted measure holds for it: top-1 and
    confident right, or under lopo a false alarm (any confident answer: the place is not
    taught)."""
    qs = {(q.get("fold"), q.get("place"), q.get("visit")): q for q in run["queries"]}
    if len(qs) != len(run["queries"]):  # queries not told apart by name: nothing to pair
        return {}
    sure = {k: q.get("confident") for k, q in qs.items()}
    if run["protocol"] == "lopo":
        return {"false alarms": {k: c is not None for k, c in sure.items()}}
    return {
        "top-1": {k: bool(q.get("correct")) for k, q in qs.items()},
        "confident right": {k: c is not None and bool(c.get("correct")) for k, c in sure.items()},
    }


def paired_line(a: str, run: dict[str, Any], b: str, other: dict[str, Any]) -> str | None:
    """Two configurations' runs on the same queries compared query by query (McNemar's
    exact test: how many each gets and the other not, and the chance of so uneven a split
    were they as good); None where their queries are not the same."""
    ha, hb = _hits(run), _hits(other)
    if not ha or not hb:
        return None
    said = []
    for name, by_a in ha.items():
        by_b = hb[name]
        if by_a.keys() != by_b.keys():
            return None
        only_a = sum(by_a[k] and not by_b[k] for k in by_a)
        only_b = sum(by_b[k] and not by_a[k] for k in by_a)
        if only_a + only_b == 0:
            said.append(f"{name} the same on every query")
            continue
        p = mcnemar(only_a, only_b)
        shown = "p < 0.001" if p < 0.001 else f"p = {p:.3f}".rstrip("0").rstrip(".")
        verdict = "apart" if p < 0.05 else "not told apart"
        said.append(f"{name} {only_a} only {a}, {only_b} only {b}, {shown} ({verdict})")
    return "    paired, query by query (McNemar's exact test): " + "; ".join(said)
